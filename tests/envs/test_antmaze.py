"""AntMaze: model structure, observation layout, task protocol, and MJX == CPU MuJoCo.

MJX on this 2-core CPU is slow to compile, so every jitted function is built once per module;
the float64 fidelity run goes to a subprocess (x64 is process-global in JAX)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from opal_jax.data import Dataset
from opal_jax.envs import antmaze
from opal_jax.envs.maps import get_maze
from opal_jax.errors import ConfigError
from tests.envs.ant_data import flipping_ant_dataset

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def env():
    return antmaze.AntMaze("umaze")


@pytest.fixture(scope="module")
def jitted(env):
    return jax.jit(env.reset), jax.jit(env.reset_to), jax.jit(env.step)


def test_custom_numerics_come_first_and_bound_contacts():
    # MJX reads custom numerics by position: anything before them would silently win.
    xml = antmaze.build_mjcf(get_maze("medium"))
    numerics = [n.get("name") for n in ET.fromstring(xml).find("custom")]
    assert numerics[:2] == ["max_contact_points", "max_geom_pairs"]
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    m = antmaze.cpu_model("medium")
    assert collision_driver._numeric(m, "max_contact_points") == 16
    assert collision_driver._numeric(m, "max_geom_pairs") == 12
    assert mjx.make_data(mjx.put_model(m))._impl.contact.dist.shape == (16,)


def test_only_torso_and_ankles_collide():
    m = antmaze.cpu_model("medium")
    names = [m.geom(i).name for i in range(m.ngeom)]
    colliding = {n for i, n in enumerate(names) if m.geom_contype[i]}
    assert colliding == {"torso_geom", "left_ankle_geom", "right_ankle_geom", "third_ankle_geom",
                         "fourth_ankle_geom"}
    # the ant never touches itself; the floor and walls never touch each other
    assert all(m.geom_conaffinity[i] == 0 for i, n in enumerate(names) if n in colliding)
    walls = [i for i, n in enumerate(names) if n.startswith("wall")]
    assert walls and all(m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 2 for i in walls)


def _walk(m, steps, tilt_deg=0.0):
    """CPU MuJoCo: the ant from qpos0 rolled by `tilt_deg` about x, driven by a fixed 1 Hz gait
    for `steps` env steps -> (qpos per step, ever-touched geom names)."""
    d = mujoco.MjData(m)
    h = np.deg2rad(tilt_deg) / 2
    d.qpos[3:7] = [np.cos(h), np.sin(h), 0, 0]
    touched, out = set(), []
    for t in range(steps):
        d.ctrl[:] = 0.8 * np.sin(2 * np.pi * t * antmaze.FRAME_SKIP * antmaze.TIMESTEP + np.arange(8) * np.pi / 2)
        for _ in range(antmaze.FRAME_SKIP):
            mujoco.mj_step(m, d)
            touched |= {m.geom(int(g)).name for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)}
        out.append(d.qpos.copy())
    return np.array(out), touched


def test_d4rl_contacts_let_every_geom_touch_and_change_nothing_while_upright():
    with pytest.raises(ConfigError, match="max_geom_pairs=-1"):  # the cull would drop upper-leg pairs
        antmaze.cpu_model("medium", antmaze.PhysicsConfig(contacts="all"))
    m_all = antmaze.cpu_model("medium", antmaze.PhysicsConfig(contacts="all", max_geom_pairs=-1))
    names = [m_all.geom(i).name for i in range(m_all.ngeom)]
    ant = [i for i, n in enumerate(names) if n != "floor" and not n.startswith("wall")]
    assert len(ant) == 13 and all(m_all.geom_contype[i] == 3 and m_all.geom_conaffinity[i] == 0 for i in ant)
    with pytest.raises(ConfigError, match="contacts"):
        antmaze.build_mjcf(None, antmaze.PhysicsConfig(contacts="legs"))
    # upright, the upper legs stay clear of the floor: both contact sets give the same motion
    feet, _ = _walk(antmaze.cpu_model(None), 50)
    every, touched = _walk(antmaze.cpu_model(None, antmaze.PhysicsConfig(contacts="all")), 50)
    np.testing.assert_array_equal(feet, every)
    assert touched <= {"floor", "torso_geom", "left_ankle_geom", "right_ankle_geom", "third_ankle_geom",
                       "fourth_ankle_geom"}
    # rolled 135 degrees (ankles up), an upper leg lands on the floor only where it may touch it
    _, touched_all = _walk(antmaze.cpu_model(None, antmaze.PhysicsConfig(contacts="all")), 20, tilt_deg=135)
    _, touched_feet = _walk(antmaze.cpu_model(None), 20, tilt_deg=135)
    upper = {n for n in names if n.startswith("aux") or n.endswith("leg_geom")}
    assert touched_all & upper and not touched_feet & upper


def test_ant_matches_d4rl():
    m = antmaze.cpu_model("umaze")
    assert (m.nq, m.nv, m.nu) == (15, 14, 8)
    assert m.opt.timestep == pytest.approx(0.02)
    # D4RL: torque = 30 * action for action in [-1, 1], in D4RL's actuator order
    assert np.allclose(m.actuator_gear[:, 0], 30.0) and np.allclose(m.actuator_ctrlrange, [-1, 1])
    joints = [m.joint(m.actuator_trnid[a, 0]).name for a in range(m.nu)]
    assert joints == ["hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3"]
    rng = {m.joint(j).name: np.rad2deg(m.jnt_range[j]).round(3).tolist() for j in range(1, m.njnt)}
    assert rng["hip_1"] == [-30, 30] and rng["ankle_1"] == [30, 70] and rng["ankle_2"] == [-70, -30]
    assert np.allclose(m.dof_armature[6:], 1.0) and np.allclose(m.dof_damping[6:], 1.0)


def test_wall_boxes_cover_exactly_the_wall_cells():
    for name in ("umaze", "medium", "large"):
        maze = get_maze(name)
        boxes = antmaze.wall_boxes(maze)
        covered = np.zeros(maze.shape, int)
        for cx, cy, hx, hy in boxes:
            assert max(hx, hy) <= maze.scaling + 1e-5  # pieces of at most 2 x 2 cells
            for i, j in np.ndindex(maze.shape):
                x, y = maze.cell_to_xy(np.array([i, j]))
                covered[i, j] += (abs(x - cx) < hx) and (abs(y - cy) < hy)
        np.testing.assert_array_equal(covered, maze.walls.astype(int))


def test_cull_keeps_every_pair_that_can_touch():
    """MJX keeps the `max_geom_pairs` pairs with the smallest (centre distance - bounding radii).
    A pair that touches has that bound <= 0, so the cull is exact if no pose ever has more than
    `max_geom_pairs` pairs with a non-positive bound. Check random upright poses in every maze."""
    k = antmaze.PhysicsConfig().max_geom_pairs
    rng = np.random.default_rng(0)
    for name in ("umaze", "medium", "large"):
        m = antmaze.cpu_model(name)
        d = mujoco.MjData(m)
        walls = np.array([i for i in range(m.ngeom) if m.geom(i).name.startswith("wall")])
        ankles = np.array([m.geom(n).id for n in ("left_ankle_geom", "right_ankle_geom", "third_ankle_geom",
                                                   "fourth_ankle_geom")])
        free = get_maze(name).free_cells
        worst = 0
        for _ in range(3000):
            xy = get_maze(name).cell_to_xy(free[rng.integers(len(free))]) + rng.uniform(-2, 2, 2)
            yaw = rng.uniform(0, 2 * np.pi)
            d.qpos[:] = m.qpos0
            d.qpos[:3] = [*xy, rng.uniform(0.3, 1.0)]
            d.qpos[3:7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            lo, hi = m.jnt_range[1:, 0], m.jnt_range[1:, 1]
            d.qpos[7:] = rng.uniform(lo, hi)
            mujoco.mj_kinematics(m, d)
            for group in (ankles, np.array([m.geom("torso_geom").id])):
                gap = (np.linalg.norm(d.geom_xpos[group][:, None] - d.geom_xpos[walls][None], axis=-1)
                       - m.geom_rbound[group][:, None] - m.geom_rbound[walls][None])
                worst = max(worst, int((gap <= 0).sum()))
        assert worst <= k, (name, worst)


def test_make_env_builds_the_ant_with_the_integrator_asked_for():
    import mujoco

    from opal_jax.envs.registry import check_integrator, integrator_label, make_env

    assert make_env("antmaze-umaze").mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    rk4 = make_env("antmaze-umaze-diverse", integrator="RK4")
    assert rk4.physics.integrator == "RK4" and rk4.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert check_integrator("antmaze-large", "Euler") is None and check_integrator("antmaze-large", "RK4") == "RK4"
    assert check_integrator("pointmaze-umaze", "Euler") is None
    # what results files and datasets record
    assert integrator_label("antmaze-medium-diverse", None) == "Euler" and integrator_label("antmaze-umaze", "RK4") == "RK4"
    assert integrator_label("pointmaze-umaze", None) is None
    with pytest.raises(ConfigError, match="not an ant"):
        make_env("pointmaze-umaze", integrator="RK4")
    with pytest.raises(ConfigError, match="choose one of"):
        make_env("antmaze-umaze", integrator="rk4")


def test_bad_physics_config():
    with pytest.raises(ConfigError):
        antmaze.build_mjcf(None, antmaze.PhysicsConfig(integrator="implicit"))
    with pytest.raises(ConfigError):
        antmaze.wall_boxes(get_maze("umaze"), 0)


@pytest.mark.timeout(600)
def test_upside_down_reads_the_torso_quaternion(env, jitted):
    obs = np.zeros((4, 29), np.float32)
    half = lambda deg: np.deg2rad(deg) / 2
    for i, deg in enumerate((0, 80, 100, 180)):  # rolled about x: the body's z axis has z = cos(deg)
        obs[i, 3:5] = np.cos(half(deg)), np.sin(half(deg))
    np.testing.assert_array_equal(np.asarray(antmaze.upside_down(obs)), [False, False, True, True])
    obs[:, 5], obs[:, 4] = obs[:, 4].copy(), 0.0  # the same rolls about y
    np.testing.assert_array_equal(np.asarray(env.upside_down(obs)), [False, False, True, True])
    assert not bool(env.upside_down(jitted[0](jax.random.PRNGKey(0)).obs))  # reset: upright


def test_cut_flips_ends_each_episode_before_its_first_flip():
    # episode 1 (rows 20-39) turns over at row 25, and back at row 28 for a step
    again = flipping_ant_dataset(upright_again=(28,))
    np.testing.assert_array_equal(again.first_rows(np.asarray(antmaze.upside_down(again.observations))), [20, 25])
    np.testing.assert_array_equal(antmaze.flip_rows(again), np.arange(40) >= 25)  # still after the first flip
    ds = flipping_ant_dataset()
    cut = antmaze.cut_flips(ds, before=2)
    np.testing.assert_array_equal(cut.episode_lengths, [20, 3])  # rows 20-22 of episode 1
    np.testing.assert_array_equal(cut.observations, ds.observations[:23])
    with pytest.raises(ConfigError, match="AntMaze"):
        antmaze.cut_flips(Dataset.from_arrays(ds.observations[:, :4], np.zeros((40, 2), np.float32)), before=0)


def test_observation_layout_and_eval_protocol(env, jitted):
    reset, reset_to, step = jitted
    assert env.observation_size == 29 and env.action_size == 8 and env.horizon == 700
    state = reset(jax.random.PRNGKey(0))
    qpos, qvel = np.asarray(state.data.qpos), np.asarray(state.data.qvel)
    obs = np.asarray(state.obs)
    np.testing.assert_array_equal(obs[:15], qpos[:15])
    np.testing.assert_array_equal(obs[15:], qvel[:14])
    np.testing.assert_array_equal(antmaze.body_state(obs), obs[2:])
    assert antmaze.body_state(obs).shape == (27,)
    # D4RL evaluation: start at the r cell (origin) with U(-0.1, 0.1) noise, goal in the eval
    # cell (3, 1) -> (0, 8) plus U[0, 1)^2
    assert np.all(np.abs(obs[:2]) <= 0.1)
    goal = np.asarray(state.info["goal"])
    assert np.all(goal >= [0, 8]) and np.all(goal < [1, 9])
    assert np.linalg.norm(qpos[3:7]) == pytest.approx(1.0, abs=1e-6)

    # a step with zero action keeps the ant near the start, no success, no reward
    nxt = step(state, jnp.zeros(8))
    assert float(nxt.reward) == 0.0 and float(nxt.done) == 0.0 and float(nxt.metrics["success"]) == 0.0
    np.testing.assert_array_equal(np.asarray(nxt.obs[:15]), np.asarray(nxt.data.qpos[:15]))

    # a goal within 0.5 of the ant: success, reward 1, the episode ends (D4RL eval)
    near = reset_to(jax.random.PRNGKey(1), jnp.zeros(2), jnp.array([0.2, 0.1]))
    nxt = step(near, jnp.zeros(8))
    assert float(nxt.metrics["success"]) == 1.0 and float(nxt.reward) == 1.0 and float(nxt.done) == 1.0
    far = reset_to(jax.random.PRNGKey(1), jnp.zeros(2), jnp.array([0.0, 8.0]))
    nxt = step(far, jnp.zeros(8))
    assert float(nxt.done) == 0.0
    assert float(nxt.metrics["distance"]) == pytest.approx(
        float(np.linalg.norm(np.asarray(nxt.obs[:2]) - [0, 8])), rel=1e-5)


_FIDELITY = textwrap.dedent("""
    import json, numpy as np, jax, jax.numpy as jnp, mujoco
    from mujoco import mjx
    from opal_jax.envs import antmaze

    def simulator(physics):  # the CPU model and its MJX rollout, jitted once for every case on it
        m = antmaze.AntMaze("umaze", physics=physics).mj_model
        mx = mjx.put_model(m)

        def rollout(qpos, qvel, actions):
            data = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=qvel))
            def one(d, a):
                d = jax.lax.scan(lambda d, _: (mjx.step(mx, d.replace(ctrl=a)), None), d, None, antmaze.FRAME_SKIP)[0]
                return d, d.qpos[:2]
            return jax.lax.scan(one, data, actions)[1]

        return m, jax.jit(rollout)

    def compare(sim, y0, vy0, amp, tilt_deg):
        m, roll = sim
        h = np.deg2rad(tilt_deg) / 2  # rolled about x
        qpos = np.r_[0, y0, 0.75, np.cos(h), np.sin(h), 0, 0, np.zeros(8)]
        qvel = np.r_[0, vy0, np.zeros(12)]
        xy = np.asarray(roll(jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(amp * gait)))
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(m, d)
        upper = {m.geom(i).name for i in range(m.ngeom) if m.geom(i).name.startswith("aux") or m.geom(i).name.endswith("leg_geom")}
        ref, wall_steps, upper_steps = [], 0, 0
        for a in amp * gait:
            d.ctrl[:] = a
            for _ in range(antmaze.FRAME_SKIP):
                mujoco.mj_step(m, d)
            ref.append(d.qpos[:2].copy())
            touching = {m.geom(g).name for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)}
            wall_steps += any("wall" in n for n in touching)
            upper_steps += bool(touching & upper)
        err = np.linalg.norm(xy - np.array(ref), axis=1)
        return {"err": err.tolist(), "wall_steps": int(wall_steps), "upper_leg_steps": int(upper_steps),
                "min_y": float(np.min(np.array(ref)[:, 1])), "travel": float(np.linalg.norm(ref[-1] - qpos[:2]))}

    t = np.arange(100) * 0.1
    gait = np.stack([np.sin(2 * np.pi * 0.8 * t + k * np.pi / 4) for k in range(8)], 1)
    feet = simulator(antmaze.PhysicsConfig())
    every = simulator(antmaze.PhysicsConfig(contacts="all", max_geom_pairs=-1))
    out = {"floor": compare(feet, 0.0, 0.0, 1.0, 0.0), "wall": compare(feet, -0.6, -3.0, 0.5, 0.0),
           "all_rolled_wall": compare(every, -0.6, -3.0, 0.8, 135.0)}
    print("RESULT" + json.dumps(out))
""")


@pytest.mark.timeout(900)
def test_mjx_matches_cpu_mujoco():
    """Same model, same start, same actions: MJX and CPU MuJoCo (float64 both, so the comparison
    is of the simulators, not of float32 rounding) agree on the ant's xy.

    Floor only: a full-amplitude gait for 100 steps (10 s). Walls: the ant is thrown at a wall
    and then walks along it; the trajectories agree while it touches the wall (first 50 steps).
    D4RL's contact set (every geom collides, no cull): the ant rolled onto its back is thrown at
    the wall, so its upper legs touch too (geoms that never collide in our set); it agrees over
    the same 50 steps. (Later, a contact that chatters on and off between substeps can be on in
    one simulator only, and the two then part: the wall cases check 50 steps for that.)
    """
    env = {**os.environ, "JAX_ENABLE_X64": "1", "PYTHONPATH": ROOT,  # make test's XLA flags (-O1) kept
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_multi_thread_eigen=false"}
    proc = subprocess.run([sys.executable, "-c", _FIDELITY], env=env, capture_output=True, text=True,
                          timeout=850, cwd=ROOT)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")]
    assert line, proc.stderr[-3000:]
    import json

    out = json.loads(line[0][len("RESULT"):])
    floor, wall, rolled = out["floor"], out["wall"], out["all_rolled_wall"]
    assert floor["travel"] > 0.3  # the gait moves the ant
    assert max(floor["err"]) < 5e-3, floor["err"]
    assert wall["wall_steps"] >= 1 and wall["min_y"] > -2.0  # touched the wall at y = -2, not crossed
    assert max(wall["err"][:50]) < 5e-3, wall["err"][:50]
    assert rolled["wall_steps"] >= 1 and rolled["upper_leg_steps"] >= 1 and rolled["min_y"] > -2.0
    assert max(rolled["err"][:50]) < 5e-3, rolled["err"][:50]


def test_default_dataset_path_keeps_rk4_data_apart_from_euler():
    """`data generate`'s default output (and `imitation`/`online`'s default input) gets -RK4 under
    RK4, so an RK4 collection never replaces the Euler file; PointMaze ignores the suffix."""
    from opal_jax.envs.registry import default_dataset_path

    assert default_dataset_path("antmaze-medium") == os.path.join("data", "antmaze-medium-diverse.hdf5")
    assert default_dataset_path("antmaze-medium-diverse", "Euler") == os.path.join("data", "antmaze-medium-diverse.hdf5")
    assert default_dataset_path("antmaze-large-diverse", "RK4") == os.path.join("data", "antmaze-large-diverse-RK4.hdf5")
    assert default_dataset_path("pointmaze-umaze-diverse", "Euler") == os.path.join("data", "pointmaze-umaze-diverse.hdf5")
    with pytest.raises(ConfigError):
        default_dataset_path("pointmaze-umaze", "RK4")
