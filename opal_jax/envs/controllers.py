"""Low-level controllers that drive a robot toward a waypoint, and the planner+controller policy
that data collection and the expert's evaluation run.

A controller is any `controller(params, obs, waypoint, key) -> action` (one robot, unbatched):
`obs` is the env's observation (xy is `obs[:2]` in PointMaze and AntMaze), `waypoint` (2,) the
planner's target. The ant's learned controller (`opal_jax.envs.expert`) has the same signature,
with its network parameters as `params`; PD needs none (`params=None`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from opal_jax.envs.planner import Planner


class Controller(Protocol):
    def __call__(self, params: Any, obs: jax.Array, waypoint: jax.Array, key: jax.Array) -> jax.Array: ...


@dataclasses.dataclass(frozen=True)
class PointPD:
    """PD on the ball: force = kp (waypoint - xy) - kd v, clipped to the action box.

    With gear 100 on 4.19 kg the ball accelerates at ~24 m/s^2 and tops out at 5 m/s, so it
    brakes in ~0.5 m: kd 0.3 keeps it from orbiting the waypoint, kp 1 saturates beyond ~1 m.
    """

    kp: float = 1.0
    kd: float = 0.3

    def __call__(self, params, obs, waypoint, key):
        del params, key
        xy, vel = obs[:2], obs[2:4]
        return jnp.clip(self.kp * (waypoint - xy) - self.kd * vel, -1.0, 1.0)


def planner_policy(planner: Planner, controller: Controller) -> Callable:
    """A stateful policy for `eval.evaluate` that follows the planner to the episode's goal.

    `policy(params, obs, goal, key) -> (action, goal)`: the carry is the goal, so evaluate with
    `init_carry=lambda state: state.info['goal']`.
    """

    def policy(params, obs, goal, key):
        k_wp, k_act = jax.random.split(key)
        waypoint = planner.waypoint(obs[:2], goal, k_wp)
        return controller(params, obs, waypoint, k_act), goal

    return policy
