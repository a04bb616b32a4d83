import numpy as np
import pytest

from opal_jax.data import Dataset
from opal_jax.errors import ConfigError, DatasetError
from tests.data.layouts import episode_arrays


def test_episode_boundaries_from_flags():
    a = episode_arrays([4, 3, 5], [True, False, False])
    ds = Dataset.from_arrays(**a)
    np.testing.assert_array_equal(ds.episode_starts, [0, 4, 7])
    np.testing.assert_array_equal(ds.episode_ends, [4, 7, 12])
    np.testing.assert_array_equal(ds.episode_lengths, [4, 3, 5])
    assert ds.num_episodes == 3 and len(ds) == 12
    assert ds.observations.dtype == np.float32 and ds.actions.dtype == np.float32
    assert ds.rewards.dtype == np.float32 and ds.terminals.dtype == np.bool_


def test_missing_timeouts_final_row_ends_episode():
    a = episode_arrays([4, 6], [True, False])
    ds = Dataset.from_arrays(a["observations"], a["actions"], a["rewards"], a["terminals"])
    np.testing.assert_array_equal(ds.episode_ends, [4, 10])
    assert ds.timeouts[-1] and not ds.terminals[-1]
    # no flags at all: one episode
    ds = Dataset.from_arrays(a["observations"].astype(np.float64), a["actions"])
    assert ds.num_episodes == 1 and ds.rewards.sum() == 0 and ds.observations.dtype == np.float32


def test_from_episodes_matches_from_arrays():
    a = episode_arrays([4, 3, 5], [True, False, True])
    flat = Dataset.from_arrays(**a)
    eps = [dict(observations=flat.observations[s:t], actions=flat.actions[s:t],
                rewards=flat.rewards[s:t], terminals=flat.terminals[s:t])
           for s, t in zip(flat.episode_starts, flat.episode_ends, strict=True)]
    ds = Dataset.from_episodes(eps)
    for f in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(ds, f), getattr(flat, f), err_msg=f)
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep["observations"], flat.observations[4:7])


def test_from_episodes_infos_and_next_obs():
    eps = [dict(observations=np.zeros((3, 2)), actions=np.zeros((3, 1)),
                next_observations=np.ones((3, 2)), infos={"goal": np.full((3, 2), e)})
           for e in range(2)]
    ds = Dataset.from_episodes(eps)
    assert ds.infos["goal"].shape == (6, 2) and ds.infos["goal"][4, 0] == 1
    assert ds.next_observations.shape == (6, 2)


def test_from_episodes_early_end_is_an_error():
    eps = [dict(observations=np.zeros((4, 2)), actions=np.zeros((4, 1)), terminals=[0, 1, 0, 0])]
    with pytest.raises(DatasetError) as e:
        Dataset.from_episodes(eps)
    assert e.value.field == "terminals" and e.value.index == 1


def test_split_episodes_whole_episodes_deterministic():
    lengths = [3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
    a = episode_arrays(lengths, [i % 2 == 0 for i in range(10)])
    ds = Dataset.from_arrays(**a)
    train, val = ds.split_episodes(0.3, seed=1)
    assert train.num_episodes == 7 and val.num_episodes == 3
    assert len(train) + len(val) == len(ds)
    # episode ids (obs[:, 1]) partition the original ones, each episode intact and in order
    ids_t, ids_v = np.unique(train.observations[:, 1]), np.unique(val.observations[:, 1])
    assert set(ids_t).isdisjoint(ids_v) and len(ids_t) + len(ids_v) == 10
    for part in (train, val):
        for s, t in zip(part.episode_starts, part.episode_ends, strict=True):
            rows = part.observations[s:t, 0]
            assert np.all(np.diff(rows) == 1)
            assert len(np.unique(part.observations[s:t, 1])) == 1
            e = int(part.observations[s, 1])
            assert part.terminals[t - 1] == (e % 2 == 0)
    train2, val2 = ds.split_episodes(0.3, seed=1)
    np.testing.assert_array_equal(val.observations, val2.observations)


def test_split_keeps_unflagged_last_episode_closed():
    a = episode_arrays([3, 4, 5], [False, False, False])
    a["timeouts"][-1] = False  # the direct constructor leaves the final row unflagged
    ds = Dataset(**a)
    np.testing.assert_array_equal(ds.episode_ends, [3, 7, 12])
    for part in ds.split_episodes(0.5, seed=0):
        assert part.num_episodes == len(np.unique(part.observations[:, 1]))
        assert (part.terminals | part.timeouts).sum() == part.num_episodes


# ------------------------------------------------------------------ bad input
def _arrays(n=10):
    return episode_arrays([n // 2, n - n // 2], [False, True])


@pytest.mark.parametrize("field,row", [("observations", 7), ("actions", 3)])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_names_field_and_first_index(field, row, bad):
    a = _arrays()
    a[field][row, 1] = bad
    a[field][row + 1, 0] = bad
    with pytest.raises(DatasetError) as e:
        Dataset.from_arrays(**a, source="x.hdf5")
    assert (e.value.field, e.value.index, e.value.source) == (field, row, "x.hdf5")
    assert f"field '{field}'" in str(e.value) and f"index {row}" in str(e.value)
    assert "x.hdf5" in str(e.value)


def test_nan_in_rewards():
    a = _arrays()
    a["rewards"][5] = np.nan
    with pytest.raises(DatasetError, match="index 5") as e:
        Dataset.from_arrays(**a)
    assert e.value.field == "rewards"


@pytest.mark.parametrize("field", ["actions", "rewards", "terminals", "timeouts"])
def test_mismatched_lengths(field):
    a = _arrays()
    a[field] = a[field][:-2]
    with pytest.raises(DatasetError, match="does not match") as e:
        Dataset.from_arrays(**a, source="f.npz")
    assert e.value.field == field and e.value.index == 8 and "f.npz" in str(e.value)


def test_wrong_dtype():
    a = _arrays()
    a["observations"] = np.array([["a", "b", "c"]] * 10)
    with pytest.raises(DatasetError, match="wrong dtype") as e:
        Dataset.from_arrays(**a)
    assert e.value.field == "observations"
    a = _arrays()
    a["actions"] = a["actions"].astype(object)
    with pytest.raises(DatasetError, match="wrong dtype") as e:
        Dataset.from_arrays(**a)
    assert e.value.field == "actions"


@pytest.mark.parametrize("field,shape", [("observations", (10,)), ("observations", (10, 2, 2)),
                                          ("actions", (10,)), ("rewards", (10, 3))])
def test_wrong_ndim(field, shape):
    a = _arrays()
    a[field] = np.zeros(shape, np.float32)
    with pytest.raises(DatasetError, match="ndim") as e:
        Dataset.from_arrays(**a)
    assert e.value.field == field


def test_empty_dataset():
    with pytest.raises(DatasetError, match="empty") as e:
        Dataset.from_arrays(np.zeros((0, 3)), np.zeros((0, 2)), source="empty.hdf5")
    assert e.value.field == "observations" and "empty.hdf5" in str(e.value)
    with pytest.raises(DatasetError, match="empty"):
        Dataset.from_episodes([])


def test_actions_outside_declared_bounds():
    a = _arrays()
    a["actions"][6, 1] = 1.5
    a["actions"][8, 0] = -2.0
    with pytest.raises(DatasetError, match="outside the declared bounds") as e:
        Dataset.from_arrays(**a, action_low=-1.0, action_high=1.0, source="b.hdf5")
    assert e.value.field == "actions" and e.value.index == 6 and "2 rows affected" in str(e.value)
    a["actions"] = np.clip(a["actions"], -1, 1)
    ds = Dataset.from_arrays(**a, action_low=-1.0, action_high=1.0)  # clipped values are in bounds
    assert ds.action_low.shape == (2,)


def test_bad_bounds():
    a = _arrays()
    with pytest.raises(DatasetError, match="exceeds") as e:
        Dataset.from_arrays(**a, action_low=1.0, action_high=-1.0)
    assert e.value.field == "action_low"
    with pytest.raises(DatasetError, match="does not fit") as e:  # 3 bounds for 2-d actions
        Dataset.from_arrays(**a, action_low=[-1, -1, -1])
    assert e.value.field == "action_low"


def test_infos_wrong_length():
    a = _arrays()
    with pytest.raises(DatasetError) as e:
        Dataset.from_arrays(**a, infos={"goal": np.zeros((9, 2))})
    assert e.value.field == "infos/goal"


def test_cut_episodes_keeps_each_episode_up_to_before_its_first_bad_row():
    # episodes of 6, 5 and 4 rows (the last one's end unflagged); obs[:, 0] = the row number
    n = 15
    timeouts = np.zeros(n, bool)
    timeouts[[5, 10]] = True
    ds = Dataset.from_arrays(np.arange(n, dtype=np.float32)[:, None], np.zeros((n, 1), np.float32),
                             rewards=np.arange(n, dtype=np.float32), timeouts=timeouts)
    bad = np.zeros(n, bool)
    bad[[4, 5]] = True  # episode 0: first bad row 4 (of rows 0-5)
    bad[6] = True  # episode 1 bad from its first row: dropped
    cut = ds.cut_episodes(bad, before=1)
    # episode 0 keeps rows 0-2 (row 4 and the one before it go), episode 1 is gone, episode 2 whole
    np.testing.assert_array_equal(cut.observations[:, 0], [0, 1, 2, 11, 12, 13, 14])
    np.testing.assert_array_equal(cut.rewards, [0, 1, 2, 11, 12, 13, 14])
    np.testing.assert_array_equal(cut.episode_lengths, [3, 4])
    assert cut.timeouts[2] and not cut.terminals.any()  # the cut episode ends in a time-out
    assert cut.timeouts[-1]  # the unflagged last row is closed
    np.testing.assert_array_equal(ds.cut_episodes(np.zeros(n, bool)).observations, ds.observations)
    np.testing.assert_array_equal(ds.cut_episodes(bad).episode_lengths, [4, 4])  # before=0: rows 0-3
    # as a terminal: the step into the first bad row ends the episode, with the given reward
    term = ds.cut_episodes(bad, terminal_reward=-7.0)
    np.testing.assert_array_equal(term.observations[:, 0], [0, 1, 2, 3, 11, 12, 13, 14])
    np.testing.assert_array_equal(term.rewards, [0, 1, 2, -7, 11, 12, 13, 14])
    np.testing.assert_array_equal(term.terminals, [0, 0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(term.timeouts, [0, 0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(term.episode_lengths, [4, 4])
    assert not ds.terminals.any() and ds.rewards[3] == 3  # the source is left as it was
    with pytest.raises(ConfigError, match="finite"):
        ds.cut_episodes(bad, terminal_reward=float("nan"))
    with pytest.raises(DatasetError, match="cut to nothing"):
        ds.cut_episodes(np.ones(n, bool))
    with pytest.raises(DatasetError, match="shape"):
        ds.cut_episodes(bad[:-1])
