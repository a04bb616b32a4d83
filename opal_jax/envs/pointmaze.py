"""PointMaze in MJX on D4RL's AntMaze maps (cell size 4): the cheap CPU stand-in for AntMaze.

The ball follows gymnasium-robotics' PointMaze (`point.xml`): two slide joints (x, y) with
damping 1, motors with gear 100 and ctrlrange [-1, 1], a 4.19 kg ball (the mass of its 0.1 m
sphere at density 1000), no gravity, timestep 0.01, Euler, and the velocity clipped to
[-5, 5] before each physics step as gymnasium does (the ball is force-driven, so its speed
would otherwise grow without bound). Differences, on purpose:
- the maze is AntMaze's (scaling 4, xy as D4RL's ant), not PointMaze's scaling 1, so the same
  maps, goals, 0.5 success radius and horizons (700 / 1000) apply to both robots;
- 5 physics steps per env step (as D4RL's ant, frame_skip 5), so a cell of 4 m takes ~16 steps
  at top speed and the 1000-step horizon fits every path in the large maze;
- the collision sphere has radius 0.25 (gymnasium: 0.1), about the ant's torso;
- walls are merged into few boxes and only ball-vs-wall contacts exist (contype/conaffinity),
  with `max_contact_points` so the constraint solver sees at most 4 rows.

Observation (4,): ball xy, ball velocity. Action (2,): force direction in [-1, 1]^2.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from opal_jax.envs import maps
from opal_jax.envs.core import MazeEnv

BALL_RADIUS = 0.25
BALL_MASS = 4.18879  # 4/3 pi 0.1^3 * 1000, gymnasium's ball
MAX_SPEED = 5.0
WALL_HEIGHT = 1.0
N_FRAMES = 5
START_NOISE = 0.1  # uniform +-0.1 on the start xy (D4RL's ant: init_qpos + U(-0.1, 0.1))


def pointmaze_xml(maze: maps.Maze) -> str:
    """MJCF of the ball in `maze`. The custom numerics must come first: MJX reads them by
    position."""
    walls = maze.wall_geoms_xml(WALL_HEIGHT, extra='contype="0" conaffinity="1" rgba="0.7 0.5 0.3 1"')
    xmin, xmax, ymin, ymax = maze.extent
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    return f"""
<mujoco model="pointmaze_{maze.name}">
  <custom>
    <numeric data="-1" name="max_geom_pairs"/>
    <numeric data="4" name="max_contact_points"/>
  </custom>
  <compiler inertiafromgeom="false" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" iterations="4" ls_iterations="8"/>
  <worldbody>
    <geom name="floor" type="plane" pos="{cx:g} {cy:g} 0" size="{(xmax - xmin) / 2:g} {(ymax - ymin) / 2:g} 0.1"
          contype="0" conaffinity="0" rgba="0.2 0.3 0.4 1"/>
    {walls}
    <body name="ball" pos="0 0 {WALL_HEIGHT / 2:g}">
      <inertial pos="0 0 0" mass="{BALL_MASS}" diaginertia="0.0167 0.0167 0.0167"/>
      <joint name="ball_x" type="slide" axis="1 0 0" damping="1" limited="false"/>
      <joint name="ball_y" type="slide" axis="0 1 0" damping="1" limited="false"/>
      <geom name="ball" type="sphere" size="{BALL_RADIUS}" contype="1" conaffinity="0" condim="1"
            friction=".5 .1 .1" margin="0.002" rgba="0.1 0.3 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor_x" joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
    <motor name="motor_y" joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"""


class PointMaze(MazeEnv):
    """See the module docstring; task options as `MazeEnv`."""

    def __init__(self, maze: str | maps.Maze = "umaze", *, reward_type: str = "sparse",
                 terminate_on_success: bool = True, start: str = "reset", n_frames: int = N_FRAMES):
        maze = maps.get_maze(maze) if isinstance(maze, str) else maze
        super().__init__(pointmaze_xml(maze), maze, n_frames, reward_type=reward_type,
                         terminate_on_success=terminate_on_success, start=start)

    def init_qpos_qvel(self, key, xy):
        # The slide joints measure displacement from the body's origin at (0, 0): qpos is xy.
        qpos = xy + jax.random.uniform(key, (2,), minval=-START_NOISE, maxval=START_NOISE)
        return qpos, jnp.zeros(2, jnp.float32)

    def get_obs(self, data):
        return jnp.concatenate([data.qpos, data.qvel])

    def get_xy(self, data):
        return data.qpos[:2]

    def physics_step(self, data, ctrl):
        return super().physics_step(data.replace(qvel=jnp.clip(data.qvel, -MAX_SPEED, MAX_SPEED)), ctrl)
