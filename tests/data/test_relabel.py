"""D_hi / D_lo relabelling against a plain Python loop over episodes and windows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.data.dataset import Dataset
from opal_jax.data.relabel import (
    behaviour_returns,
    flat_transitions,
    high_level_starts,
    label_windows,
    relabel,
    relabel_high_level,
)
from opal_jax.errors import ConfigError

C, GAMMA = 3, 0.9


def make_dataset(with_next: bool):
    rng = np.random.default_rng(0)
    # (length, ends in terminal?): long/short episodes, terminal and time-out ends, one shorter than c
    layout = [(7, False), (5, True), (2, True), (3, False), (6, True), (4, False)]
    eps = []
    for length, term in layout:
        ep = {"observations": rng.standard_normal((length, 2)).astype(np.float32),
              "actions": rng.uniform(-1, 1, (length, 1)).astype(np.float32),
              "rewards": rng.integers(0, 2, length).astype(np.float32),
              "terminals": np.zeros(length, bool), "timeouts": np.zeros(length, bool)}
        (ep["terminals"] if term else ep["timeouts"])[-1] = True
        if with_next:
            ep["next_observations"] = rng.standard_normal((length, 2)).astype(np.float32)
        eps.append(ep)
    return Dataset.from_episodes(eps), eps


def toy_encoder(obs, act, mask):
    # depends on every real step and on nothing that is masked
    m = mask[..., None]
    mu = jnp.concatenate([jnp.sum(m * obs, axis=-2), jnp.sum(m * act * jnp.arange(1, obs.shape[-2] + 1)[:, None], axis=-2)], -1)
    return mu, jnp.zeros_like(mu)


def reference(eps, c, gamma, with_next):
    """Plain loop: one row per admissible window."""
    rows = []
    for ep in eps:
        T = len(ep["rewards"])
        terminal_end = bool(ep["terminals"][-1])
        for t in range(T):
            L = min(c, T - t)
            if L < c and not terminal_end:
                continue  # would cross a time-out
            done = terminal_end and t + L == T
            if t + c < T:
                s_c = ep["observations"][t + c]
            elif done:
                s_c = None  # unused
            elif with_next:
                s_c = ep["next_observations"][T - 1]
            else:
                continue  # successor unknown
            R = sum(gamma ** k * ep["rewards"][t + k] for k in range(L))
            W = sum(gamma ** k for k in range(L))
            obs, act = ep["observations"][t:t + L], ep["actions"][t:t + L]
            z = np.concatenate([obs.sum(0), (act[:, 0] * np.arange(1, L + 1)).sum(0, keepdims=True)])
            rows.append(dict(s0=ep["observations"][t], z=z, R=R, W=W, s_c=s_c, done=done,
                             obs=obs, act=act, L=L))
    return rows


@pytest.mark.parametrize("with_next", [False, True])
def test_high_and_low_level_equal_python_loop(with_next):
    ds, eps = make_dataset(with_next)
    d_hi, d_lo = relabel(toy_encoder, ds, C, GAMMA, chunk=4)  # chunk < M: exercises padding
    ref = reference(eps, C, GAMMA, with_next)
    assert d_hi.size == len(ref) == d_lo.size
    for i, r in enumerate(ref):
        np.testing.assert_allclose(d_hi.observations[i], r["s0"])
        np.testing.assert_allclose(d_hi.actions[i], r["z"], rtol=1e-5, atol=1e-5)
        assert d_hi.rewards[i] == pytest.approx(r["R"], rel=1e-6)
        assert d_hi.discount_sum[i] == pytest.approx(r["W"], rel=1e-6)
        assert bool(d_hi.dones[i]) == r["done"]
        if r["s_c"] is not None:
            np.testing.assert_allclose(d_hi.next_observations[i], r["s_c"])
        # D_lo: the window's real steps, then padding that is masked out
        L = r["L"]
        np.testing.assert_array_equal(d_lo.mask[i], [1.0] * L + [0.0] * (C - L))
        np.testing.assert_allclose(d_lo.observations[d_lo.index[i, :L]], r["obs"])
        np.testing.assert_allclose(d_lo.actions[d_lo.index[i, :L]], r["act"])
        np.testing.assert_allclose(d_lo.z[i], d_hi.actions[i])


def test_flat_transitions_equal_python_loop():
    ds, eps = make_dataset(False)
    tr = flat_transitions(ds)
    ref = reference(eps, 1, GAMMA, False)
    assert tr.size == len(ref)
    for i, r in enumerate(ref):
        np.testing.assert_allclose(tr.actions[i], r["act"][0])
        assert tr.rewards[i] == r["R"] and bool(tr.dones[i]) == r["done"] and tr.discount_sum[i] == 1.0


def test_opal_encoder_batched_equals_one_window_at_a_time():
    from opal_jax.agents import opal

    ds, eps = make_dataset(True)
    cfg = opal.OPALConfig(obs_dim=2, act_dim=1, c=C, latent_dim=2, hidden=8, gru_layers=1)
    params = opal.init(jax.random.PRNGKey(0), cfg).params
    d_hi, d_lo = relabel((params, cfg), ds, C, GAMMA, chunk=5)
    one = jax.jit(lambda o, a, m: opal.encode(params, cfg, o, a, m)[0])
    for i in range(0, d_hi.size, 4):
        idx, m = d_lo.index[i], d_lo.mask[i]
        mu = one(ds.observations[idx][None], ds.actions[idx][None], m[None])
        np.testing.assert_allclose(d_hi.actions[i], mu[0], rtol=1e-4, atol=1e-5)
    # sampled latents differ from the mean but reproduce under the same key
    a = relabel_high_level((params, cfg), ds, C, GAMMA, z_mode="sample", key=jax.random.PRNGKey(3))
    b = relabel_high_level((params, cfg), ds, C, GAMMA, z_mode="sample", key=jax.random.PRNGKey(3))
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.allclose(a.actions, d_hi.actions)


def test_bad_arguments():
    ds, _ = make_dataset(False)
    with pytest.raises(ConfigError):
        relabel(toy_encoder, ds, 0, GAMMA)
    with pytest.raises(ConfigError):
        relabel(toy_encoder, ds, C, 1.5)
    with pytest.raises(ConfigError):
        relabel(toy_encoder, ds, C, GAMMA, z_mode="median")
    with pytest.raises(ConfigError):
        relabel(toy_encoder, ds, C, GAMMA, z_mode="sample")  # no key


def test_label_windows_are_every_full_window_or_a_fixed_subset():
    ds, eps = make_dataset(False)
    want = []  # plain loop: every window of c steps inside one episode, terminal or not
    for ep in eps:
        for t in range(len(ep["rewards"]) - C + 1):
            mu, _ = toy_encoder(ep["observations"][t:t + C][None], ep["actions"][t:t + C][None], np.ones((1, C)))
            want.append((ep["observations"][t], np.asarray(mu[0])))
    s0, z = label_windows(toy_encoder, ds, C, chunk=4)
    assert len(s0) == len(want) == z.shape[0]
    for i, (s, mu) in enumerate(want):
        np.testing.assert_allclose(s0[i], s)
        np.testing.assert_allclose(z[i], mu, rtol=1e-5, atol=1e-6)
    sub_s0, sub_z = label_windows(toy_encoder, ds, C, num_windows=5, seed=1)
    again = label_windows(toy_encoder, ds, C, num_windows=5, seed=1)
    assert len(sub_s0) == 5
    np.testing.assert_array_equal(sub_z, again[1])
    rows = [int(np.flatnonzero(np.all(s0 == s, axis=1))[0]) for s in sub_s0]
    assert len(set(rows)) == 5  # drawn without replacement, each with its own label
    np.testing.assert_allclose(sub_z, z[rows], rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError):
        label_windows(toy_encoder, ds, C, num_windows=-1)


def _one_episode(length: int, terminal: bool, reward_at_end: float) -> Dataset:
    r = np.zeros(length, np.float32)
    r[-1] = reward_at_end
    flags = np.zeros(length, bool)
    flags[-1] = True
    return Dataset.from_arrays(np.zeros((length, 2), np.float32), np.zeros((length, 1), np.float32), r,
                               terminals=flags if terminal else None, timeouts=None if terminal else flags)


def test_behaviour_returns_known_answers():
    g = 0.99
    # no reward and a time-out: r - 1 sits at its fixed point -1 / (1 - gamma) on every row
    np.testing.assert_allclose(behaviour_returns(_one_episode(50, False, 0.0), g, 1.0, -1.0), -100.0, rtol=1e-12)
    # the goal at the terminal row T - 1: r - 1 pays -1 per step before it and 0 there
    T = 30
    n = T - 1 - np.arange(T)  # steps left before the goal
    np.testing.assert_allclose(behaviour_returns(_one_episode(T, True, 1.0), g, 1.0, -1.0), -(1 - g ** n) / (1 - g),
                               rtol=1e-12, atol=1e-12)
    # 10 r - 5: -5 per step, +5 at the goal
    np.testing.assert_allclose(behaviour_returns(_one_episode(T, True, 1.0), g, 10.0, -5.0),
                               -5 * (1 - g ** n) / (1 - g) + 5 * g ** n, rtol=1e-12)
    # unshaped 0/1 with a time-out: the tail is 0, so only the reward at the end counts
    np.testing.assert_allclose(behaviour_returns(_one_episode(T, False, 1.0), g), g ** n, rtol=1e-12)
    with pytest.raises(ConfigError, match="gamma"):
        behaviour_returns(_one_episode(5, False, 0.0), 1.0)


def test_behaviour_returns_equal_a_plain_loop_and_compose_over_windows():
    ds, eps = make_dataset(False)
    scale, shift = 10.0, -5.0
    tail = shift / (1 - GAMMA)
    ref = []
    for ep in eps:
        T, r = len(ep["rewards"]), scale * ep["rewards"].astype(np.float64) + shift
        for t in range(T):
            G = sum(GAMMA ** (k - t) * r[k] for k in range(t, T))
            ref.append(G + (0.0 if ep["terminals"][-1] else GAMMA ** (T - t) * tail))
    got = behaviour_returns(ds, GAMMA, scale, shift)
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    # a window's shaped reward plus gamma^L times the return where it ends is the return where it starts
    starts = high_level_starts(ds, C)
    np.testing.assert_array_equal(behaviour_returns(ds, GAMMA, scale, shift, rows=starts), got[starts])
    hi = relabel_high_level(toy_encoder, ds, C, GAMMA)
    for i, t in enumerate(starts.tolist()):
        end = int(ds.row_episode_end[t])
        L = min(C, end - t)
        after = 0.0 if hi.dones[i] else (got[t + L] if t + L < end else tail)
        assert got[t] == pytest.approx(scale * hi.rewards[i] + shift * hi.discount_sum[i] + GAMMA ** L * after, rel=1e-5)
