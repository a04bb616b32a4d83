"""AntMaze in MJX: D4RL's ant in a maze built from a map array (SPEC §5).

The ant is D4RL's (`d4rl/locomotion/assets/ant.xml`): the same bodies, joints, ranges,
armature/damping, contact parameters, `timestep=0.02` and `frame_skip=5` (one env step = 0.1 s).
D4RL's motors take torques in [-30, 30] with gear 1 and its `NormalizedBoxEnv` maps the agent's
[-1, 1] onto that range; we write `gear=30, ctrlrange=[-1, 1]`, the same torque for the same action.

What differs from D4RL, for MJX's sake (docs/notes/ant.md measures and justifies each):
- Euler integration instead of RK4 (one dynamics evaluation per substep instead of four).
- Walls are merged into few boxes and only the torso and the four lower legs ("ankles", the
  feet) touch them; only the ankles and the torso touch the floor. D4RL lets every ant geom
  touch floor and walls; the upper legs never reach either while the ant is upright.
  `PhysicsConfig(contacts="all")` builds D4RL's set; it does not make the ant flip less
  (docs/notes/ant.md, "Contacts and flipping").
- Elliptic friction cones instead of pyramidal ones (see `PhysicsConfig.cone`).
- No collision margin (D4RL: 0.01), see `PhysicsConfig.margin`.
- The solver runs 4 Newton iterations with 8 line-search steps (MuJoCo's default is 100 / 50,
  and vmapped Newton always runs to its worst case).
- `max_contact_points` / `max_geom_pairs` are the first `<custom>` numerics, because MJX reads
  custom numerics by position.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from opal_jax.envs import maps
from opal_jax.envs.core import MazeEnv
from opal_jax.envs.maps import SUCCESS_RADIUS, Maze, get_maze
from opal_jax.errors import ConfigError

TIMESTEP = 0.02  # D4RL ant.xml
FRAME_SKIP = 5  # D4RL AntEnv: MujocoEnv(file, 5)
GEAR = 30.0  # D4RL: ctrlrange [-30, 30], gear 1
WALL_HEIGHT = 2.0  # D4RL: maze_height 0.5 * scaling 4 (box half-height 1)
# D4RL's `<custom>` init_qpos (z = 0.55, bent ankles) is unused: gym's MujocoEnv takes
# `init_qpos = data.qpos` at load, i.e. qpos0 = the torso at z = 0.75 with every joint at 0.
INIT_QPOS = (0.0, 0.0, 0.75) + (1.0, 0.0, 0.0, 0.0) + (0.0,) * 8

OBS_SIZE = 29  # qpos[0:15] + qvel[0:14]
ACTION_SIZE = 8
BODY_SIZE = 27  # the observation without xy: what the goal-reaching controller sees

# Collision bits. Bit 1: the floor, bit 2: the walls. A contact needs contype & conaffinity.
_FOOT = 'contype="3" conaffinity="0"'  # ankles and torso: floor and walls
_NONE = 'contype="0" conaffinity="0"'  # upper legs: nothing
CONTACTS = ("feet", "all")  # `PhysicsConfig.contacts`


def ant_body_xml(contacts: str = "feet") -> str:
    """D4RL's ant body (names, geoms, joints, ranges), with our contact bits: 'feet' lets the
    torso and the ankles touch floor and walls, 'all' every geom (D4RL's contacts)."""
    if contacts not in CONTACTS:
        raise ConfigError(f"contacts must be one of {CONTACTS}, got {contacts!r}")
    upper = _FOOT if contacts == "all" else _NONE
    legs = [
        # body name, aux dir, ankle axis, ankle range, geom names (aux, leg, ankle)
        ("front_left_leg", (1, 1), "-1 1 0", "30 70", ("aux_1_geom", "left_leg_geom", "left_ankle_geom"), 1),
        ("front_right_leg", (-1, 1), "1 1 0", "-70 -30", ("aux_2_geom", "right_leg_geom", "right_ankle_geom"), 2),
        ("back_leg", (-1, -1), "-1 1 0", "-70 -30", ("aux_3_geom", "back_leg_geom", "third_ankle_geom"), 3),
        ("right_back_leg", (1, -1), "1 1 0", "30 70", ("aux_4_geom", "rightback_leg_geom", "fourth_ankle_geom"), 4),
    ]
    parts = []
    for name, (sx, sy), axis, rng, (g_aux, g_leg, g_ankle), k in legs:
        a = f"{0.2 * sx:g} {0.2 * sy:g} 0.0"
        b = f"{0.4 * sx:g} {0.4 * sy:g} 0.0"
        parts.append(f"""
      <body name="{name}" pos="0 0 0">
        <geom name="{g_aux}" type="capsule" size="0.08" fromto="0.0 0.0 0.0 {a}" {upper}/>
        <body name="aux_{k}" pos="{a}">
          <joint name="hip_{k}" type="hinge" pos="0.0 0.0 0.0" axis="0 0 1" range="-30 30"/>
          <geom name="{g_leg}" type="capsule" size="0.08" fromto="0.0 0.0 0.0 {a}" {upper}/>
          <body pos="{a}">
            <joint name="ankle_{k}" type="hinge" pos="0.0 0.0 0.0" axis="{axis}" range="{rng}"/>
            <geom name="{g_ankle}" type="capsule" size="0.08" fromto="0.0 0.0 0.0 {b}" {_FOOT}/>
          </body>
        </body>
      </body>""")
    return f"""
    <body name="torso" pos="0 0 0.75">
      <geom name="torso_geom" type="sphere" size="0.25" pos="0 0 0" {_FOOT}/>
      <joint name="root" type="free" limited="false" pos="0 0 0" axis="0 0 1" armature="0" damping="0"/>{"".join(parts)}
    </body>"""


# D4RL's actuator order (hip_4, ankle_4, hip_1, ankle_1, ...): action i drives the same joint.
_ACTUATED = ("hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Static simulation settings (hashable: they shape the compiled step)."""

    integrator: str = "Euler"
    """'Euler' (ours, for MJX speed) or 'RK4' (D4RL's)."""
    cone: str = "elliptic"
    """Friction cone. D4RL uses MuJoCo's default 'pyramidal', but MJX and CPU MuJoCo orient the
    pyramid's tangent axes differently for plane contacts, so the same model then diverges by
    ~1 m in 100 steps; the elliptic cone is rotation-invariant and MJX matches CPU MuJoCo."""
    margin: float = 0.0
    """Geom collision margin. D4RL has 0.01 (contacts act from a 0.02 gap on), but MJX's
    capsule-box test reports no contact at a positive gap, so a margin makes MJX and CPU MuJoCo
    disagree at every wall touch."""
    iterations: int = 4
    """Newton iterations of the constraint solver."""
    ls_iterations: int = 8
    """Line-search iterations per Newton step."""
    max_contact_points: int = 16
    """Contacts kept per step (the deepest), i.e. solver rows; -1 for no limit."""
    max_geom_pairs: int = 12
    """Collision pairs per geom-type group (ankle-wall, torso-wall) kept by MJX's cull, which
    ranks pairs by centre distance minus bounding radii; -1 checks every pair. The cull is only
    safe if every pair that can touch ranks in the top k: with walls cut into pieces of at most
    `wall_piece_cells`^2 cells, at most 10 ankle-wall pairs ever have a non-positive bound in
    any of the three mazes (tests/envs/test_antmaze.py checks), so 12 drops no contact."""
    wall_piece_cells: int = 2
    """Merged wall rectangles are cut into pieces of at most this many cells per side: long
    boxes have huge bounding spheres, which would defeat the cull."""
    contacts: str = "feet"
    """Which ant geoms collide with floor and walls: 'feet' (ours: the torso and the four
    ankles; the upper legs never reach the floor while the ant is upright) or 'all' (D4RL's:
    every geom). 'all' in a maze needs `max_geom_pairs=-1` (`build_mjcf` raises otherwise):
    the cull's bound above counts ankles only."""


def wall_boxes(maze: Maze, piece_cells: int = 2) -> np.ndarray:
    """(B, 4) (cx, cy, half_x, half_y): the maze's merged wall rectangles, cut into pieces of at
    most `piece_cells` x `piece_cells` cells."""
    if piece_cells < 1:
        raise ConfigError(f"wall_piece_cells={piece_cells} must be >= 1")
    s = maze.scaling
    out = []
    for i0, j0, i1, j1 in maps.merge_rectangles(maze.walls):
        for a in range(i0, i1 + 1, piece_cells):
            for b in range(j0, j1 + 1, piece_cells):
                lo = maze.cell_to_xy(np.array([a, b])) - s / 2
                hi = maze.cell_to_xy(np.array([min(a + piece_cells - 1, i1), min(b + piece_cells - 1, j1)])) + s / 2
                out.append([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2])
    return np.array(out, dtype=np.float32).reshape(-1, 4)


def build_mjcf(maze: Maze | None, physics: PhysicsConfig = PhysicsConfig()) -> str:
    """The full MJCF of D4RL's ant in `maze` (None: an open arena with only the floor)."""
    if physics.integrator not in ("Euler", "RK4"):
        raise ConfigError(f"integrator must be 'Euler' or 'RK4', got {physics.integrator!r}")
    if physics.cone not in ("elliptic", "pyramidal"):
        raise ConfigError(f"cone must be 'elliptic' or 'pyramidal', got {physics.cone!r}")
    if maze is not None and physics.contacts == "all" and physics.max_geom_pairs >= 0:
        raise ConfigError(
            f"contacts='all' in a maze needs max_geom_pairs=-1, got {physics.max_geom_pairs}: the cull's "
            "bound counts ankle-wall pairs only, and the upper legs would add pairs it could drop")
    numerics = []
    # MJX reads custom numerics by position: these two must come first.
    if physics.max_contact_points >= 0:
        numerics.append(f'<numeric name="max_contact_points" data="{physics.max_contact_points}"/>')
    if physics.max_geom_pairs >= 0:
        numerics.append(f'<numeric name="max_geom_pairs" data="{physics.max_geom_pairs}"/>')
    custom = f"<custom>{''.join(numerics)}</custom>" if numerics else ""
    walls = "" if maze is None else "\n    ".join(
        f'<geom name="wall_{k}" type="box" pos="{cx:g} {cy:g} {WALL_HEIGHT / 2:g}" '
        f'size="{hx:g} {hy:g} {WALL_HEIGHT / 2:g}" contype="0" conaffinity="2" rgba="0.7 0.5 0.3 1"/>'
        for k, (cx, cy, hx, hy) in enumerate(wall_boxes(maze, physics.wall_piece_cells)))
    motors = "\n".join(
        f'    <motor joint="{j}" ctrlrange="-1 1" ctrllimited="true" gear="{GEAR:g}"/>' for j in _ACTUATED)
    return f"""<mujoco model="antmaze">
  <compiler inertiafromgeom="true" angle="degree" coordinate="local"/>
  <option timestep="{TIMESTEP}" integrator="{physics.integrator}" solver="Newton" cone="{physics.cone}"
          iterations="{physics.iterations}" ls_iterations="{physics.ls_iterations}"/>
  {custom}
  <default>
    <joint limited="true" armature="1" damping="1"/>
    <geom condim="3" conaffinity="0" margin="{physics.margin:g}" friction="1 0.5 0.5" solref=".02 1" solimp=".8 .8 .01"
          rgba="0.8 0.6 0.4 1" density="5.0"/>
  </default>
  <worldbody>
    <light directional="true" diffuse="1 1 1" specular=".1 .1 .1" pos="0 0 1.3" dir="-0 0 -1.3"/>
    <geom name="floor" pos="0 0 0" size="40 40 40" type="plane" contype="0" conaffinity="1" rgba="0.8 0.9 0.8 1"/>
    {walls}
    {ant_body_xml(physics.contacts)}
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


@functools.cache
def cpu_model(maze_name: str | None, physics: PhysicsConfig = PhysicsConfig()) -> mujoco.MjModel:
    """CPU MuJoCo model (cached): `maze_name` in 'umaze' | 'medium' | 'large', or None (arena)."""
    maze = None if maze_name is None else get_maze(maze_name)
    return mujoco.MjModel.from_xml_string(build_mjcf(maze, physics))


def observation(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """D4RL's 29-d AntMaze observation: qpos[0:15] (xy first) + qvel[0:14]."""
    return jnp.concatenate([qpos[:15], qvel[:14]], axis=-1)


def body_state(obs: jax.Array) -> jax.Array:
    """The observation without xy: the controller's 27-d body state."""
    return obs[..., 2:]


def upside_down(obs: jax.Array) -> jax.Array:
    """True where the torso's z axis points down (the ant lies on its back, from which it
    cannot get up): 1 - 2 (q_x^2 + q_y^2) < 0 for the torso quaternion (w, x, y, z) = obs[3:7]."""
    return 1.0 - 2.0 * (obs[..., 4] ** 2 + obs[..., 5] ** 2) < 0.0


def flip_rows(ds, what: str = "flips") -> np.ndarray:
    """(N,) bool: the rows of `ds` at or after their episode's first upside-down ant state.
    ConfigError naming `what` unless the observations are AntMaze's (qpos 15 + qvel 14, the
    torso quaternion at 3:7)."""
    if ds.obs_dim != OBS_SIZE:
        raise ConfigError(f"{what} needs AntMaze observations ({OBS_SIZE} dims), {ds.source} has {ds.obs_dim}")
    first = ds.first_rows(np.asarray(upside_down(ds.observations)))
    return np.arange(len(ds)) >= np.repeat(first, ds.episode_lengths)


def cut_flips(ds, before: int, terminal_reward: float | None = None):
    """`ds` with every episode cut at its first upside-down ant state, `before` steps earlier
    (Dataset.cut_episodes); prints what was cut. With `terminal_reward` the step into the flip
    ends its episode as a terminal with that reward (else the cut is a time-out). ConfigError
    unless the observations are AntMaze's (`flip_rows`)."""
    what = "cut_flips" if terminal_reward is None else "flip_terminal"
    bad = flip_rows(ds, what)  # its first row in each episode is the first flip's
    flipped = int(np.sum(np.maximum.reduceat(bad, ds.episode_starts)))  # a Dataset has >= 1 row
    cut = ds.cut_episodes(bad, before, source=f"{ds.source} [cut at flips]", terminal_reward=terminal_reward)
    print(f"{what}: {flipped} of {ds.num_episodes} episodes flip; {len(cut)} of {len(ds)} rows kept, "
          f"{cut.num_episodes} episodes" + ("" if terminal_reward is None else
                                            f", each flip a terminal with reward {terminal_reward:g}"), flush=True)
    return cut


def reached(xy: jax.Array, goal: jax.Array) -> jax.Array:
    """D4RL's success test: torso xy within 0.5 of the goal."""
    return jnp.linalg.norm(xy - goal, axis=-1) <= SUCCESS_RADIUS


RESET_NOISE = 0.1  # D4RL AntEnv.reset_model: qpos + U(-0.1, 0.1), qvel + 0.1 N(0, 1)


def init_qpos_qvel(key: jax.Array, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """D4RL's ant reset around `xy`: qpos0 + U(-0.1, 0.1) (xy included), qvel ~ 0.1 N(0, 1)."""
    k_pos, k_vel = jax.random.split(key)
    qpos = jnp.asarray(INIT_QPOS, jnp.float32)
    qpos = qpos + jax.random.uniform(k_pos, qpos.shape, minval=-RESET_NOISE, maxval=RESET_NOISE)
    qpos = qpos.at[:2].add(xy)
    # D4RL leaves the perturbed quaternion unnormalised (MuJoCo normalises it on the first step);
    # normalising here keeps the first observation on the unit sphere like every later one.
    qpos = qpos.at[3:7].set(qpos[3:7] / jnp.linalg.norm(qpos[3:7]))
    qvel = RESET_NOISE * jax.random.normal(k_vel, (14,), jnp.float32)
    return qpos, qvel


class AntMaze(MazeEnv):
    """D4RL's AntMaze task (SPEC §5) on our MJX ant: 29-d obs, 8-d action in [-1, 1].

    Task options as `core.MazeEnv`: `reward_type` 'sparse' (1 on success) | 'dense'
    (-||goal - xy||), `terminate_on_success` (D4RL evaluation: the episode ends on success),
    `start` 'reset' (the r cell) | 'random' (any free cell). `physics` picks the integrator and
    the MJX contact/solver limits (all static).
    """

    def __init__(self, maze: str | Maze = "medium", *, reward_type: str = "sparse",
                 terminate_on_success: bool = True, start: str = "reset",
                 physics: PhysicsConfig = PhysicsConfig()):
        maze = get_maze(maze) if isinstance(maze, str) else maze
        self.physics = physics
        super().__init__(build_mjcf(maze, physics), maze, FRAME_SKIP, reward_type=reward_type,
                         terminate_on_success=terminate_on_success, start=start)

    def init_qpos_qvel(self, key, xy):
        return init_qpos_qvel(key, xy)

    def get_obs(self, data):
        return observation(data.qpos, data.qvel)

    def get_xy(self, data):
        return data.qpos[:2]

    def upside_down(self, obs):
        """Per observation: is the ant on its back? (`eval.make_evaluator` reports it at the end.)"""
        return upside_down(obs)
