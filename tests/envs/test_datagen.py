"""`data generate` end to end on a tiny PointMaze dataset: D4RL layout, 1000-step time-outs,
reward labels recomputed from the stored states, goal switching, determinism."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from opal_jax.envs import datagen, maps

pytestmark = pytest.mark.timeout(900)
N, T = 2500, 1000


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "pm.hdf5"
    rc = datagen.main(["--env", "pointmaze-umaze-diverse", "--num-transitions", str(N), "--seed", "3",
                       "--num-envs", "2", "--out", str(out)])
    assert rc == 0
    return out


def test_file_is_d4rl_layout_and_loads(generated):
    from opal_jax.data import load_dataset

    with h5py.File(generated, "r") as f:
        for key, shape in [("observations", (N, 4)), ("actions", (N, 2)), ("rewards", (N,)),
                           ("terminals", (N,)), ("timeouts", (N,)), ("infos/goal", (N, 2)),
                           ("infos/qpos", (N, 2)), ("infos/qvel", (N, 2))]:
            assert f[key].shape == shape, key
        assert f["terminals"].dtype == np.bool_
    ds = load_dataset(generated)
    assert len(ds) == N and ds.obs_dim == 4
    assert generated.with_suffix(".png").stat().st_size > 10_000


def test_only_ant_files_record_an_integrator_and_a_pointmaze_refuses_rk4(generated):
    from opal_jax.data.loaders import read_metadata
    from opal_jax.errors import ConfigError

    meta = read_metadata(str(generated))
    assert meta["seed"] == 3 and "integrator" not in meta  # the ball has no integrator choice
    with pytest.raises(ConfigError, match="not an ant"):
        datagen.collect("pointmaze-umaze-diverse", 10, integrator="RK4")


def test_time_outs_every_1000_steps(generated):
    with h5py.File(generated, "r") as f:
        timeouts, terminals = f["timeouts"][:], f["terminals"][:]
    expected = np.zeros(N, bool)
    expected[[T - 1, 2 * T - 1, N - 1]] = True
    np.testing.assert_array_equal(timeouts | (terminals & expected), expected)
    assert not np.any(timeouts & ~expected)


def test_rewards_match_recomputation_from_states(generated):
    with h5py.File(generated, "r") as f:
        obs, nobs = f["observations"][:], f["next_observations"][:]
        rew, term = f["rewards"][:], f["terminals"][:]
        qpos, qvel, goal = f["infos/qpos"][:], f["infos/qvel"][:], f["infos/goal"][:]
        eval_goal = f["metadata/eval_goal"][:]
        actions = f["actions"][:]
    m = maps.get_maze("umaze")
    assert np.all(eval_goal - m.eval_goal_xy >= 0) and np.all(eval_goal - m.eval_goal_xy < 1)
    np.testing.assert_allclose(qpos, obs[:, :2])
    np.testing.assert_allclose(qvel, obs[:, 2:])
    in_episode = (np.arange(N) % T) != T - 1
    in_episode[-1] = False
    np.testing.assert_allclose(nobs[:-1][in_episode[:-1]], obs[1:][in_episode[:-1]])
    # reward[t] = 1 iff the next xy is within 0.5 of the evaluation goal, from infos/qpos[t+1]
    next_xy = np.where(in_episode[:, None], np.roll(qpos, -1, axis=0), nobs[:, :2])
    dist = np.linalg.norm(next_xy - eval_goal, axis=1)
    clear = np.abs(dist - 0.5) > 1e-4
    np.testing.assert_array_equal(rew[clear], (dist[clear] <= 0.5).astype(np.float32))
    assert rew.sum() > 0  # the data visit the evaluation goal
    np.testing.assert_array_equal(term, rew > 0)
    assert np.all(np.abs(actions) <= 1) and np.any(np.abs(actions) == 1)
    # a new commanded goal is drawn exactly when the previous one was reached
    changed = np.any(goal[1:] != goal[:-1], axis=1) & in_episode[:-1]
    reached = np.linalg.norm(nobs[:-1, :2] - goal[:-1], axis=1) <= 0.5
    np.testing.assert_array_equal(changed, reached & in_episode[:-1])
    assert changed.sum() >= 3
    assert np.all(m.walls[tuple(m.xy_to_cell(goal).T)] == 0)


def test_deterministic_and_independent_of_batching(generated):
    ds, meta = datagen.collect("pointmaze-umaze-diverse", N, seed=3, num_envs=3, chunk=50, progress=False)
    with h5py.File(generated, "r") as f:
        np.testing.assert_array_equal(ds.observations, f["observations"][:])
        np.testing.assert_array_equal(ds.actions, f["actions"][:])
        np.testing.assert_array_equal(ds.infos["goal"], f["infos/goal"][:])
        np.testing.assert_array_equal(meta["eval_goal"], f["metadata/eval_goal"][:])


def test_play_cells_are_dead_ends_junctions_reset_and_goal():
    um, med = maps.get_maze("umaze"), maps.get_maze("medium")
    assert um.play_cells.tolist() == [[1, 1], [3, 1]]  # the U's two ends = reset and goal cells
    cells = {tuple(c) for c in med.play_cells.tolist()}
    assert len(cells) == 8 and med.reset_cell in cells and med.eval_goal_cell in cells
    assert (2, 2) in cells and (6, 5) in cells  # a junction and the dead end
    assert all(med.is_free(c) for c in cells) and (1, 2) not in cells  # (1, 2): a plain corridor cell


def test_play_protocol_starts_and_goals_come_from_the_play_cells():
    maze = maps.get_maze("medium")
    ds, meta = datagen.collect("pointmaze-medium-play", 600, seed=1, num_envs=3, episode_length=200,
                               chunk=100, progress=False)
    assert meta["protocol"] == "play" and meta["dataset"] == "pointmaze-medium-play"
    play = {tuple(c) for c in maze.play_cells.tolist()}
    starts = ds.observations[::200, :2]
    goal_cells = {tuple(c) for c in maze.xy_to_cell(ds.infos["goal"]).tolist()}
    assert {tuple(c) for c in maze.xy_to_cell(starts).tolist()} <= play
    assert goal_cells <= play and len(goal_cells) >= 2  # several of the fixed cells serve as goals
