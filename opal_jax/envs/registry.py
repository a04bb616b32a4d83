"""Names -> environments, controllers and data-collection protocols.

Env names are `<robot>-<maze>`: robot `pointmaze` | `antmaze`, maze `umaze` | `medium` | `large`.
Dataset names add the collection protocol, D4RL style: `antmaze-medium-diverse`. `make_env`
accepts either (the protocol suffix is ignored) and builds the D4RL evaluation task by default:
start at the reset cell, goal = evaluation cell + U[0, 1)^2, sparse reward, episode ends on
success. The horizon (700 umaze, 1000 medium/large) is `env.horizon`; wrap with
`EpisodeWrapper(env, env.horizon)` for training.

AntMaze lives in `opal_jax.envs.antmaze` (class `AntMaze(maze, *, reward_type,
terminate_on_success, start)`, a `MazeEnv`) and is imported only when asked for, so PointMaze
users never build the ant.
"""

from __future__ import annotations

import dataclasses
import importlib
import os

from opal_jax.envs import maps
from opal_jax.errors import ConfigError

ROBOTS = ("pointmaze", "antmaze")
PROTOCOLS = ("diverse", "play")
_ENV_CLASSES = {"pointmaze": ("opal_jax.envs.pointmaze", "PointMaze"),
                "antmaze": ("opal_jax.envs.antmaze", "AntMaze")}


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    robot: str
    maze: str
    protocol: str | None = None  # dataset collection protocol: 'diverse' or 'play'

    @property
    def env_name(self) -> str:
        return f"{self.robot}-{self.maze}"

    @property
    def dataset_name(self) -> str:
        return f"{self.env_name}-{self.protocol or 'diverse'}"

    @property
    def horizon(self) -> int:
        return maps.HORIZON[self.maze]


def parse_name(name: str) -> EnvSpec:
    """'antmaze-medium-diverse' -> EnvSpec('antmaze', 'medium', 'diverse')."""
    parts = str(name).lower().split("-")
    if len(parts) not in (2, 3) or parts[0] not in ROBOTS or parts[1] not in maps.LAYOUTS \
            or (len(parts) == 3 and parts[2] not in PROTOCOLS):
        raise ConfigError(
            f"unknown environment or dataset name {name!r}; expected <robot>-<maze>[-<protocol>] with "
            f"robot in {ROBOTS}, maze in {tuple(maps.LAYOUTS)}, protocol in {PROTOCOLS} "
            f"(e.g. 'pointmaze-umaze', 'antmaze-medium-diverse')")
    return EnvSpec(parts[0], parts[1], parts[2] if len(parts) == 3 else None)


def env_names() -> list[str]:
    return [f"{r}-{m}" for r in ROBOTS for m in maps.LAYOUTS]


INTEGRATORS = ("Euler", "RK4")


def check_integrator(name: str, integrator: str | None) -> str | None:
    """The ant's MJX integrator for env `name`, normalised: None for our default (Euler, or any
    PointMaze), 'RK4' for D4RL's. Raises ConfigError for another name, or RK4 for a PointMaze."""
    if integrator is None:
        return None
    if integrator not in INTEGRATORS:
        raise ConfigError(f"integrator {integrator!r}: choose one of {INTEGRATORS}")
    if parse_name(name).robot != "antmaze":
        if integrator != "Euler":
            raise ConfigError(f"integrator {integrator!r} is an AntMaze setting; {name} is not an ant")
        return None
    return None if integrator == "Euler" else integrator


def integrator_label(name: str, integrator: str | None) -> str | None:
    """What a results file or dataset records: 'Euler' or 'RK4' for an ant, None for a PointMaze."""
    return (check_integrator(name, integrator) or "Euler") if parse_name(name).robot == "antmaze" else None


def default_dataset_path(name: str, integrator: str | None = None) -> str:
    """Where `data generate` writes env `name`'s dataset by default, and where `imitation` and
    `online` look for it: data/<dataset name>.hdf5, or data/<dataset name>-RK4.hdf5 for an ant
    collected under RK4, so that file never replaces the Euler one (the GPU scripts' `data_file`
    names the same)."""
    integ = check_integrator(name, integrator)
    return os.path.join("data", f"{parse_name(name).dataset_name}{'-' + integ if integ else ''}.hdf5")


def resolve_integrator(name: str, integrator: str | None, dataset: str | None) -> str | None:
    """The ant integrator a run on env `name` uses (None = Euler, our default): `integrator` (a
    flag), or the one the `dataset` file records (`data generate` writes `metadata/integrator`),
    so a policy is evaluated on the physics its data were collected with. Raises ConfigError when
    the two disagree; a file that records none (D4RL's own, Minari, older files) takes the flag."""
    asked = check_integrator(name, integrator)
    if not dataset:
        return asked
    from opal_jax.data.loaders import read_metadata

    said = read_metadata(dataset).get("integrator")
    if said is None:
        return asked
    recorded = check_integrator(name, str(said))
    if integrator is not None and asked != recorded:
        raise ConfigError(f"--integrator {integrator}: {dataset} was collected with {said}; "
                          "use the physics of the data (drop --integrator)")
    return recorded


def make_env(name: str, *, integrator: str | None = None, **kwargs):
    """Build an env by name. kwargs go to the env class: `reward_type='sparse'|'dense'`,
    `terminate_on_success=True`, `start='reset'|'random'` (+ robot-specific ones).
    `integrator` ('Euler', the default, or 'RK4' as D4RL's ant) builds the ant with that MJX
    integrator (`antmaze.PhysicsConfig`); a PointMaze takes only Euler."""
    spec = parse_name(name)
    module, cls = _ENV_CLASSES[spec.robot]
    integrator = check_integrator(name, integrator)
    if integrator is not None:
        from opal_jax.envs.antmaze import PhysicsConfig

        kwargs["physics"] = PhysicsConfig(integrator=integrator)
    return getattr(importlib.import_module(module), cls)(spec.maze, **kwargs)


def make_controller(name: str):
    """(controller, params) that follows waypoints in this env: PD for the ball, the trained
    expert for the ant (`opal_jax.envs.expert.load_controller(maze)`, weights from the
    committed file)."""
    spec = parse_name(name)
    if spec.robot == "pointmaze":
        from opal_jax.envs.controllers import PointPD

        return PointPD(), None
    expert = importlib.import_module("opal_jax.envs.expert")
    return expert.load_controller(spec.maze)
