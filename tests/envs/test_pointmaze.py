"""PointMaze in MJX: agrees with CPU MuJoCo on the same model, stays out of walls, and the PD
controller with the planner reaches the evaluation goal."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from opal_jax.envs import controllers, pointmaze
from opal_jax.envs.eval import evaluate
from opal_jax.envs.planner import get_planner
from opal_jax.envs.registry import make_env

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def umaze():
    return make_env("pointmaze-umaze")


@pytest.fixture(scope="module")
def roll(umaze):
    """jit(data, actions (T, 2)) -> the mjx.Data after each of the T env steps (`pipeline_step`),
    stacked; one compilation for the tests below (they roll the same number of steps)."""
    return jax.jit(lambda data, actions: jax.lax.scan(lambda d, a: (umaze.pipeline_step(d, a),) * 2, data, actions)[1])


def _init(umaze, qpos, qvel):
    """`pipeline_init` jitted, committed to the device like `mjx.forward`'s output (whose model
    arrays are), so `roll` compiles once for both."""
    return jax.device_put(jax.jit(umaze.pipeline_init)(jnp.asarray(qpos), jnp.asarray(qvel)), jax.devices()[0])


def test_model_is_small_and_contacts_are_ball_vs_walls(umaze):
    m = umaze.mj_model
    assert m.nq == 2 and m.nu == 2 and umaze.observation_size == 4 and umaze.action_size == 2
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_array_equal(m.actuator_gear[:, 0], 100)
    np.testing.assert_array_equal(umaze.action_low, -1)
    # MJX reads custom numerics by position: the contact limits must come first
    assert m.names[m.name_numericadr[0]:].split(b"\0")[0] == b"max_geom_pairs"
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    ball = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball")
    for g in range(m.ngeom):  # only the ball may collide, and only with walls
        collides = (m.geom_contype[g] & m.geom_conaffinity[ball]) or (m.geom_contype[ball] & m.geom_conaffinity[g])
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        assert bool(collides) == name.startswith("wall_"), name


def test_steps_after_pipeline_init_equal_steps_after_a_full_forward(umaze, roll):
    """`pipeline_init` runs only the kinematics, not `mjx.forward`: the steps that follow are
    bit-identical, here from a start pressed into the east wall (a contact at the first step)."""
    from mujoco import mjx

    light = _init(umaze, [9.7, 0.3], [2.0, -1.0])
    full = jax.jit(mjx.forward)(umaze.sys, light)  # what pipeline_init ran before (warm start still 0)
    np.testing.assert_array_equal(light.qpos, full.qpos)
    np.testing.assert_array_equal(light.xpos, full.xpos)  # body poses are there before a step
    # 100 steps, as the next test rolls (one compilation of `roll`)
    actions = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (100, 2)), jnp.float32).at[0].set(1.0)
    a, b = roll(light, actions), roll(full, actions)
    assert float(jnp.max(jnp.abs(b.qfrc_constraint[0]))) > 0  # the wall pushed back at the first step
    for field in ("qpos", "qvel", "qacc", "qacc_warmstart", "time"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_mjx_matches_cpu_mujoco(umaze, roll):
    """Same initial state, same actions (driving into walls and along them), 100 env steps."""
    rng = np.random.default_rng(0)
    actions = np.clip(np.repeat(rng.uniform(-1, 1, size=(10, 2)), 10, axis=0) + [0.6, 0.0], -1, 1)
    actions = actions.astype(np.float32)
    data0 = _init(umaze, [0.3, -0.05], np.zeros(2, np.float32))
    mjx_xy = np.asarray(roll(data0, jnp.asarray(actions)).qpos)

    m = umaze.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = [0.3, -0.05]
    cpu_xy = []
    for a in actions:
        for _ in range(umaze.n_frames):
            d.qvel[:] = np.clip(d.qvel, -pointmaze.MAX_SPEED, pointmaze.MAX_SPEED)
            d.ctrl[:] = a
            mujoco.mj_step(m, d)
        cpu_xy.append(d.qpos.copy())
    cpu_xy = np.array(cpu_xy)
    assert np.abs(cpu_xy).max() > 5  # it went somewhere
    assert np.max(np.abs(cpu_xy[:, 0] - 9.75) < 0.05)  # ... and leaned on the east wall
    # free flight agrees to float32 precision; MJX's soft-contact solve differs from MuJoCo's at
    # the millimetre level per wall contact (measured: 8 cm after 100 steps with 3 contacts)
    first_contact = int(np.argmax(np.abs(cpu_xy[:, 1] + 1.75) < 0.01))
    assert first_contact > 5
    np.testing.assert_allclose(mjx_xy[:first_contact], cpu_xy[:first_contact], atol=1e-4)
    np.testing.assert_allclose(mjx_xy, cpu_xy, atol=0.15)


def test_ball_never_enters_walls(umaze):
    """Full force in 8 directions for 60 steps from the start: xy stays inside free cells,
    at least the ball radius (minus solver softness) away from every wall box."""
    dirs = np.array([[np.cos(t), np.sin(t)] for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)], np.float32)

    def roll(key, direction):
        s = umaze.reset(key)

        def f(s, _):
            s = umaze.step(s, direction)
            return s, umaze.get_xy(s.data)
        return jax.lax.scan(f, s, None, 60)[1]

    xy = np.asarray(jax.jit(jax.vmap(roll))(jax.random.split(jax.random.PRNGKey(0), 8), dirs)).reshape(-1, 2)
    boxes = umaze.maze.wall_boxes
    gap = np.maximum(np.abs(xy[:, None, :] - boxes[None, :, :2]) - boxes[None, :, 2:], 0)
    inside = np.all(np.abs(xy[:, None, :] - boxes[None, :, :2]) < boxes[None, :, 2:], axis=-1)
    assert not inside.any()
    assert np.linalg.norm(gap, axis=-1).min() > pointmaze.BALL_RADIUS - 0.05


def test_pd_controller_with_planner_reaches_the_goal(umaze):
    policy = controllers.planner_policy(get_planner("umaze"), controllers.PointPD())
    r = evaluate(umaze, policy, None, jax.random.PRNGKey(0), num_episodes=4,
                 init_carry=lambda s: s.info["goal"])
    assert r["success_rate"] == 1.0
    assert r["mean_steps_to_success"] < umaze.horizon
    assert r["final_distance"] <= 0.5
