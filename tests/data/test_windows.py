import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from opal_jax.data import Dataset, all_windows, sample_windows, window_starts
from opal_jax.errors import ConfigError, DatasetError
from tests.data.layouts import episode_arrays


def brute_force_starts(lengths, terminal_last, c, allow_terminal_tail=False):
    """Python loops over episodes and offsets: the answer window_starts must give."""
    out, row = [], 0
    for length, term in zip(lengths, terminal_last, strict=True):
        for k in range(length):
            if k + c <= length or (allow_terminal_tail and term):
                out.append(row + k)
        row += length
    return out


episode_layouts = st.lists(st.tuples(st.integers(1, 14), st.booleans()), min_size=1, max_size=12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layout=episode_layouts, c=st.integers(1, 8), tail=st.booleans())
def test_window_starts_match_brute_force(layout, c, tail):
    lengths, term = [n for n, _ in layout], [t for _, t in layout]
    ds = Dataset.from_arrays(**episode_arrays(lengths, term))
    want = brute_force_starts(lengths, term, c, tail)
    if not want:
        with pytest.raises(DatasetError, match="shorter than c"):
            window_starts(ds, c, tail)
        return
    got = window_starts(ds, c, tail)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)


def _check_windows(batch, c, terminal_of_episode):
    """Every window: real steps are consecutive rows of one episode; padding (mask 0) only
    follows a terminal and repeats it; s_c is the next row or the terminal itself."""
    obs = np.asarray(batch.observations)
    mask = np.asarray(batch.mask)
    rows, eps = obs[..., 0].astype(int), obs[..., 1].astype(int)
    for b in range(obs.shape[0]):
        n_real = int(mask[b].sum())
        assert n_real >= 1 and np.all(mask[b, :n_real] == 1) and np.all(mask[b, n_real:] == 0)
        assert np.all(np.diff(rows[b, :n_real]) == 1)
        assert len(set(eps[b])) == 1, "window crosses an episode end"
        assert rows[b, 0] == int(np.asarray(batch.starts)[b])
        if n_real < c:
            assert terminal_of_episode[eps[b, 0]], "padding after a time-out"
            assert np.all(rows[b, n_real:] == rows[b, n_real - 1])
            assert np.all(np.asarray(batch.rewards)[b, n_real:] == 0)
            assert np.all(np.asarray(batch.terminals)[b, n_real - 1:])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layout=episode_layouts, c=st.integers(1, 8), tail=st.booleans())
def test_all_windows_never_cross_an_episode_end(layout, c, tail):
    lengths, term = [n for n, _ in layout], [t for _, t in layout]
    if not brute_force_starts(lengths, term, c, tail):
        return
    ds = Dataset.from_arrays(**episode_arrays(lengths, term))
    _check_windows(all_windows(ds, c, tail), c, term)


# the jitted sampler compiles once per array shape: keep the total length fixed (60 rows, cut
# into random episodes) and tile the valid starts to a fixed count, so examples share compilations
fixed_length_layouts = st.lists(st.integers(1, 59), max_size=8, unique=True).map(
    lambda cuts: np.diff([0, *sorted(cuts), 60]).tolist())
_sample = jax.jit(sample_windows, static_argnums=(2, 3))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lengths=fixed_length_layouts, term_bits=st.integers(0, 2**9 - 1), c=st.sampled_from([1, 4]),
       tail=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_sampled_windows_never_cross_an_episode_end(lengths, term_bits, c, tail, seed):
    term = [bool(term_bits >> e & 1) for e in range(len(lengths))]
    if not brute_force_starts(lengths, term, c, tail):
        return
    ds = Dataset.from_arrays(**episode_arrays(lengths, term))
    data = ds.to_device(c, allow_terminal_tail=tail)
    data = data.replace(starts=data.starts[jnp.arange(60) % data.num_windows])
    batch = _sample(data, jax.random.key(seed), 32, c)
    assert batch.observations.shape == (32, c, 3) and batch.actions.shape == (32, c, 2)
    assert batch.rewards.shape == batch.mask.shape == batch.terminals.shape == (32, c)
    assert batch.next_observation.shape == (32, 3)
    _check_windows(batch, c, term)


def test_sample_is_jittable_and_deterministic():
    a = episode_arrays([12, 9, 15], [False, True, False])
    data = Dataset.from_arrays(**a).to_device(4)
    b1, b2 = _sample(data, jax.random.key(3), 2000, 4), _sample(data, jax.random.key(3), 2000, 4)
    np.testing.assert_array_equal(b1.observations, b2.observations)
    # uniform over the valid starts: all of them are drawn in a large batch
    np.testing.assert_array_equal(np.unique(np.asarray(b1.starts)), np.asarray(data.starts))
    b3 = _sample(data, jax.random.key(4), 2000, 4)
    assert not np.array_equal(b1.starts, b3.starts)
    # vmappable over keys with data shared (the trainer's in_axes=None)
    keys = jax.random.split(jax.random.key(1), 3)
    vb = jax.vmap(lambda k: sample_windows(data, k, 8, 4))(keys)
    assert vb.observations.shape == (3, 8, 4, 3)


def test_terminal_tail_known_answer():
    # episode 0: 5 steps ending in a terminal; episode 1: 4 steps ending in a time-out
    a = episode_arrays([5, 4], [True, False])
    ds = Dataset.from_arrays(**a)
    np.testing.assert_array_equal(window_starts(ds, 3), [0, 1, 2, 5, 6])
    np.testing.assert_array_equal(window_starts(ds, 3, allow_terminal_tail=True), [0, 1, 2, 3, 4, 5, 6])
    w = all_windows(ds, 3, allow_terminal_tail=True)
    np.testing.assert_array_equal(w.observations[..., 0], [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4],
                                                          [4, 4, 4], [5, 6, 7], [6, 7, 8]])
    np.testing.assert_array_equal(w.mask, [[1, 1, 1]] * 3 + [[1, 1, 0], [1, 0, 0]] + [[1, 1, 1]] * 2)
    # s_c: the next row inside an episode; a terminal has no stored successor, so itself
    np.testing.assert_array_equal(w.next_observation[:, 0], [3, 4, 4, 4, 4, 8, 8])
    np.testing.assert_array_equal(w.rewards[3], [a["rewards"][3], a["rewards"][4], 0])
    np.testing.assert_array_equal(w.terminals[3], [False, True, True])


def test_stored_next_observations_give_s_c():
    a = episode_arrays([5, 4], [True, False])
    nxt = a["observations"] + 100
    ds = Dataset.from_arrays(**a, next_observations=nxt)
    w = all_windows(ds, 3, allow_terminal_tail=True)
    np.testing.assert_array_equal(w.next_observation[:, 0], np.array([2, 3, 4, 4, 4, 7, 8]) + 100)
    b = _sample(ds.to_device(3, allow_terminal_tail=True), jax.random.key(0), 32, 3)
    ends = np.minimum(np.asarray(b.starts) + 2, np.where(np.asarray(b.starts) < 5, 4, 8))
    np.testing.assert_array_equal(np.asarray(b.next_observation[:, 0]), ends + 100)


def test_all_windows_rows_are_the_dataset_rows():
    a = episode_arrays([7, 6], [False, False])
    ds = Dataset.from_arrays(**a)
    w = all_windows(ds, 4)
    for b, t in enumerate(w.starts):
        np.testing.assert_array_equal(w.actions[b], ds.actions[t:t + 4])
        np.testing.assert_array_equal(w.observations[b], ds.observations[t:t + 4])
        np.testing.assert_array_equal(w.next_observation[b], ds.observations[min(t + 4, ds.episode_ends[
            int(t >= 7)] - 1)])


def test_episodes_all_shorter_than_c():
    a = episode_arrays([3, 5, 2], [False, False, False])
    ds = Dataset.from_arrays(**a, source="short.hdf5")
    with pytest.raises(DatasetError) as e:
        window_starts(ds, 6)
    msg = str(e.value)
    assert "short.hdf5" in msg and "field 'episode_lengths'" in msg and "index 1" in msg
    assert "c=6" in msg and "5 steps" in msg
    with pytest.raises(DatasetError):
        ds.to_device(6)


def test_bad_c_and_mismatched_c():
    ds = Dataset.from_arrays(**episode_arrays([5], [False]))
    for c in (0, -1, 2.5, True):
        with pytest.raises(ConfigError):
            window_starts(ds, c)
    with pytest.raises(ConfigError, match="built for c=2"):
        sample_windows(ds.to_device(2), jax.random.key(0), 4, 3)


def test_device_data_is_a_pytree_with_static_c():
    ds = Dataset.from_arrays(**episode_arrays([5, 6], [True, False]))
    data = ds.to_device(2)
    leaves = jax.tree_util.tree_leaves(data)
    assert all(isinstance(x, jnp.ndarray) for x in leaves)
    assert data.c == 2 and data.num_windows == 9 and data.num_transitions == 11
    np.testing.assert_array_equal(data.episode_end, [5] * 5 + [11] * 6)
    np.testing.assert_array_equal(data.next_observations[4], ds.observations[4])  # terminal: itself
