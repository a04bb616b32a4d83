"""Closed-loop fidelity of primitives (envs/fidelity.py) on PointMaze umaze, with known answers:
windows recorded by playing the prior-mean latent are reproduced exactly by that latent."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax import primitives as P
from opal_jax.agents.opal import OPALConfig, init_params
from opal_jax.data import Dataset
from opal_jax.data.windows import WindowBatch
from opal_jax.envs import fidelity
from opal_jax.envs.registry import make_env
from opal_jax.errors import ConfigError, DatasetError

C = 5


@pytest.fixture(scope="module")
def setup():
    env = make_env("pointmaze-umaze", terminate_on_success=False)
    cfg = OPALConfig(obs_dim=4, act_dim=2, c=C, latent_dim=2, hidden=16, gru_layers=1)
    prim = P.Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), 4))
    qpos = np.asarray(states.data.qpos, np.float32)
    qvel = np.asarray(states.data.qvel, np.float32) + np.float32(0.3)
    fns = (jax.jit(env.restore), jax.jit(env.step), jax.jit(lambda o, zk: P.decode(prim, o, zk)))
    return env, prim, qpos, qvel, fns


def record(fns, qpos, qvel, z):
    """Plain Python: play z from each restored state for c steps -> a WindowBatch and xy paths."""
    restore, step, decode = fns
    obs, act, nxt, paths = [], [], [], []
    for qp, qv, zk in zip(qpos, qvel, z, strict=True):
        s = restore(jnp.asarray(qp), jnp.asarray(qv), jnp.zeros(2))
        o_seq, a_seq, xy = [], [], [np.asarray(s.data.qpos[:2])]
        for _ in range(C):
            a = decode(s.obs, jnp.asarray(zk))
            o_seq.append(np.asarray(s.obs))
            a_seq.append(np.asarray(a))
            s = step(s, a)
            xy.append(np.asarray(s.data.qpos[:2]))
        obs.append(o_seq), act.append(a_seq), nxt.append(np.asarray(s.obs)), paths.append(xy)
    n = len(qpos)
    wb = WindowBatch(observations=np.asarray(obs, np.float32), actions=np.asarray(act, np.float32),
                     rewards=np.zeros((n, C), np.float32), terminals=np.zeros((n, C), bool),
                     mask=np.ones((n, C), np.float32), next_observation=np.asarray(nxt, np.float32))
    return wb, np.asarray(paths)


def test_closed_loop_xy_equals_stepping_by_hand(setup):
    env, prim, qpos, qvel, fns = setup
    z = np.asarray(jax.random.normal(jax.random.key(2), (len(qpos), 2)))
    _, paths = record(fns, qpos, qvel, z)
    got = np.asarray(fidelity.closed_loop_xy(prim, env, qpos, qvel, z))
    assert got.shape == (len(qpos), C + 1, 2)
    np.testing.assert_allclose(got, paths, atol=1e-5)
    assert np.abs(paths[:, -1] - paths[:, 0]).max() > 1e-3  # the decoder does move the ball


def test_window_fidelity_known_answers(setup):
    env, prim, qpos, qvel, fns = setup
    obs0 = np.concatenate([qpos, qvel], -1)
    z_prior = np.asarray(P.prior(prim, jnp.asarray(obs0))[0])
    wb, paths = record(fns, qpos, qvel, z_prior)
    per = fidelity.window_fidelity(prim, env, wb, qpos, qvel)
    # the recorded windows are what the prior-mean latent does: its closed-loop error is zero, and
    # so are the errors of restoring the start states and of replaying the recorded actions
    np.testing.assert_allclose(per["prior_error"], 0.0, atol=1e-5)
    np.testing.assert_allclose(per["restore_error"], 0.0, atol=1e-6)
    np.testing.assert_allclose(per["replay_error"], 0.0, atol=1e-5)  # the simulation is deterministic
    np.testing.assert_allclose(per["displacement"], np.linalg.norm(paths[:, -1] - paths[:, 0], axis=-1), atol=1e-6)
    # the posterior latent's error is that of playing the encoder's mean from the same states
    z_post = P.encode(prim, jnp.asarray(wb.observations), jnp.asarray(wb.actions))
    xy_post = np.asarray(fidelity.closed_loop_xy(prim, env, qpos, qvel, z_post))[:, -1]
    np.testing.assert_allclose(per["posterior_error"], np.linalg.norm(xy_post - paths[:, -1], axis=-1), atol=1e-5)
    # a latent far from the prior mean leads elsewhere: the error is not zero by construction
    far = np.asarray(fidelity.closed_loop_xy(prim, env, qpos, qvel, z_prior + 25.0))[:, -1]
    assert np.linalg.norm(far - paths[:, -1], axis=-1).min() > 1e-3
    s = fidelity.summarize(per)
    assert s["num_windows"] == len(qpos)
    assert s["displacement_median"] == pytest.approx(float(np.median(per["displacement"])))
    assert s["prior_error_median"] == pytest.approx(0.0, abs=1e-5)
    assert s["posterior_beats_standing_still"] == float(np.mean(per["posterior_error"] < per["displacement"]))


def test_held_out_windows_use_pretraining_split_and_need_physics_state():
    rng = np.random.default_rng(0)
    n, ep = 120, 20
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[ep - 1::ep] = True
    infos = {"qpos": obs[:, :2].copy(), "qvel": obs[:, 2:].copy()}
    ds = Dataset.from_arrays(obs, rng.uniform(-1, 1, (n, 2)).astype(np.float32), timeouts=timeouts, infos=infos)
    val = ds.split_episodes(0.5, seed=3)[1]
    wb, qp, qv = fidelity.held_out_windows(ds, C, num_windows=10_000, val_fraction=0.5, split_seed=3)
    assert wb.observations.shape[0] == val.num_episodes * (ep - C + 1)  # every full window, none crossing
    np.testing.assert_array_equal(qp, wb.observations[:, 0, :2])
    np.testing.assert_array_equal(qv, wb.observations[:, 0, 2:])
    wb4, _, _ = fidelity.held_out_windows(ds, C, num_windows=4, val_fraction=0.5, split_seed=3)
    assert wb4.observations.shape[0] == 4
    no_state = Dataset.from_arrays(obs, rng.uniform(-1, 1, (n, 2)).astype(np.float32), timeouts=timeouts)
    with pytest.raises(DatasetError, match="infos/qpos"):
        fidelity.held_out_windows(no_state, C, 8)


def test_prior_episodes_report_rates_and_flips(setup):
    # (that envs without `upside_down` report no flips is eval.make_evaluator's test)
    _, prim, _, _, _ = setup
    tipping = make_env("pointmaze-umaze")  # 'on its back' whenever x < 100: every episode ends flipped
    tipping.upside_down = lambda obs: obs[..., 0] < 100.0
    out = fidelity.prior_episodes(prim, tipping, 3, horizon=30)
    assert out["prior_episodes"] == 3
    assert all(0.0 <= out[k] <= 1.0 for k in ("prior_mean_success", "prior_sample_success"))
    assert out["prior_mean_flipped"] == 1.0 and out["prior_sample_flipped"] == 1.0
    with pytest.raises(ConfigError):
        fidelity.prior_episodes(prim, tipping, 0)



def test_check_cli_runs_episode_checks_without_a_dataset(setup, tmp_path):
    """`primitives check --num-windows 0 --prior-episodes N` needs no dataset: the episodes start at
    the env's reset, and the summary says no dataset was read."""
    import json

    _, prim, _, _, _ = setup
    prim.save(str(tmp_path / "prim"))
    out = tmp_path / "check.json"
    assert fidelity.main(["--primitives", str(tmp_path / "prim"), "--env", "pointmaze-umaze", "--num-windows", "0",
                          "--prior-episodes", "2", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["prior_episodes"] == 2 and summary["dataset"] is None
    assert "num_windows" not in summary  # no window was replayed
    assert 0.0 <= summary["prior_mean_success"] <= 1.0


def test_oracle_episodes_known_answers():
    """c = 1 with z = the planned action and a decoder that plays z: the oracle is the controller,
    so both report the same rates; a decoder that ignores z (the ball stays put) never succeeds;
    the real encoder/decoder path runs and reports rates; an upside-down test reports flips."""
    from opal_jax.envs.controllers import PointPD

    env = make_env("pointmaze-umaze")
    tipping = make_env("pointmaze-umaze")
    tipping.upside_down = lambda obs: obs[..., 0] < 100.0  # 'on its back' everywhere
    cfg = OPALConfig(obs_dim=4, act_dim=2, c=1, latent_dim=2, hidden=8, gru_layers=1)
    prim = P.Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)
    first_action = lambda p, obs_seq, act_seq: act_seq[0]  # noqa: E731
    play_z = lambda p, obs, z: z  # noqa: E731
    # (the upside-down test changes only what is reported: the ball's episodes are env's)
    out = fidelity.oracle_episodes(prim, tipping, PointPD(), None, 4, horizon=150, encode_fn=first_action,
                                   decode_fn=play_z)
    assert out["oracle_episodes"] == 4
    assert out["controller_success"] == 1.0  # PD + planner reach the umaze goal within 150 steps
    assert out["oracle_success"] == out["controller_success"]
    assert out["oracle_flipped"] == 1.0 and out["controller_flipped"] == 1.0
    still = fidelity.oracle_episodes(prim, env, PointPD(), None, 4, horizon=150, encode_fn=first_action,
                                     decode_fn=lambda p, obs, z: jnp.zeros(2), with_controller=False)
    assert still["oracle_success"] == 0.0 and "controller_success" not in still  # the controller: `out`'s
    assert "oracle_flipped" not in still  # an env without the upside-down test reports no flips
    # noise on z: 0 leaves the oracle the controller; noise far above the actions' range (the
    # ball's actions are clipped to [-1, 1]) turns the plan into a random walk that misses the goal
    assert out["oracle_z_noise"] == 0.0
    noisy = fidelity.oracle_episodes(prim, env, PointPD(), None, 4, horizon=150, encode_fn=first_action,
                                     decode_fn=play_z, z_noise=10.0, with_controller=False)
    assert noisy["oracle_z_noise"] == 10.0 and noisy["oracle_success"] < out["controller_success"] == 1.0
    with pytest.raises(ConfigError, match="z_noise"):
        fidelity.oracle_episodes(prim, env, PointPD(), None, 2, horizon=10, z_noise=-1.0)
    cfg5 = OPALConfig(obs_dim=4, act_dim=2, c=C, latent_dim=2, hidden=8, gru_layers=1)
    real = fidelity.oracle_episodes(P.Primitives(params=init_params(jax.random.key(0), cfg5), config=cfg5), tipping,
                                    PointPD(), None, 2, horizon=23, with_controller=False)  # 23: the last window
    assert 0.0 <= real["oracle_success"] <= 1.0 and real["oracle_flipped"] == 1.0  # is cut at the horizon
    with pytest.raises(ConfigError):
        fidelity.oracle_episodes(prim, env, PointPD(), None, 0)
    mazeless = make_env("pointmaze-umaze")
    mazeless.maze = None  # an env with nothing to plan in
    with pytest.raises(ConfigError, match="maze"):
        fidelity.oracle_episodes(prim, mazeless, PointPD(), None, 2, horizon=10)


def test_replay_episodes_known_answers(setup):
    """Episodes recorded with latents the check does not know: the recorded actions re-play them
    exactly (the simulation is deterministic), and the `posterior` and `prior` ways equal stepping
    by hand with the encoder's latent of each recorded window and with the prior mean."""
    env, prim, qpos, qvel, fns = setup
    restore, step, decode = fns
    prior_mean = jax.jit(lambda o: P.prior(prim, o)[0])
    encode = jax.jit(lambda o, a: P.encode(prim, o, a))
    steps, n_ep = 3 * C, len(qpos)

    def play(qp, qv, pick_z):  # plain Python: z = pick_z(k, obs) at the start of window k
        s = restore(jnp.asarray(qp), jnp.asarray(qv), jnp.zeros(2))
        obs, act = [], []
        for t in range(steps):
            if t % C == 0:
                z = pick_z(t // C, s.obs)
            a = decode(s.obs, z)
            obs.append(np.asarray(s.obs)), act.append(np.asarray(a))
            s = step(s, a)
        return np.asarray(obs), np.asarray(act), np.asarray(s.obs)

    z_true = 3.0 * np.asarray(jax.random.normal(jax.random.key(5), (n_ep, 3, 2)))
    rec = [play(qp, qv, lambda k, o, i=i: jnp.asarray(z_true[i, k])) for i, (qp, qv) in enumerate(zip(qpos, qvel, strict=True))]
    obs = np.concatenate([r[0] for r in rec]).astype(np.float32)
    act = np.concatenate([r[1] for r in rec]).astype(np.float32)
    nxt = np.concatenate([np.concatenate([r[0][1:], r[2][None]]) for r in rec]).astype(np.float32)
    timeouts = np.zeros(len(obs), bool)
    timeouts[steps - 1::steps] = True
    infos = {"qpos": np.repeat(qpos, steps, 0), "qvel": np.repeat(qvel, steps, 0)}  # only row 0 of each is read
    ds = Dataset.from_arrays(obs, act, timeouts=timeouts, infos=infos, next_observations=nxt)
    final = np.asarray([r[2] for r in rec])

    post, prior = [], []
    for i, (qp, qv) in enumerate(zip(qpos, qvel, strict=True)):
        o_i, a_i = obs[i * steps:(i + 1) * steps], act[i * steps:(i + 1) * steps]
        z_rec = encode(jnp.asarray(o_i.reshape(3, C, -1)), jnp.asarray(a_i.reshape(3, C, -1)))
        post.append(play(qp, qv, lambda k, o, z_rec=z_rec: z_rec[k])[2])
        prior.append(play(qp, qv, lambda k, o: prior_mean(o))[2])
    hand = {"posterior": np.asarray(post), "prior": np.asarray(prior)}

    tipping = make_env("pointmaze-umaze", terminate_on_success=False)
    cut = float(np.median(final[:, 0]))  # 'on its back' where x < the median final x of the recordings
    tipping.upside_down = lambda o: o[..., 0] < cut
    out = fidelity.replay_episodes(prim, tipping, ds, num_episodes=10, steps=steps, val_fraction=0.0)
    assert out["replay_episodes"] == n_ep and out["replay_steps"] == steps
    assert out["replay_xy_error_median"] < 1e-4
    assert out["recorded_flipped"] == out["replay_flipped"] == 0.5
    for way, f in hand.items():
        err = np.linalg.norm(f[:, :2] - final[:, :2], axis=-1)
        assert out[f"{way}_xy_error_median"] == pytest.approx(float(np.median(err)), abs=1e-4)
        assert out[f"{way}_flipped"] == float(np.mean(f[:, 0] < cut))
        assert np.median(err) > 1e-3  # the recordings' latents were neither: the check sees the difference

    with pytest.raises(ConfigError, match="multiple of c"):
        fidelity.replay_episodes(prim, tipping, ds, 2, steps=C + 1, val_fraction=0.0)
    with pytest.raises(DatasetError, match="no held-out episode has"):
        fidelity.replay_episodes(prim, tipping, ds, 2, steps=steps + C, val_fraction=0.0)
    with pytest.raises(DatasetError, match="infos/qpos"):
        fidelity.replay_episodes(prim, tipping, Dataset.from_arrays(obs, act, timeouts=timeouts), 2, steps=C,
                                 val_fraction=0.0)
