"""opal_jax: OPAL primitives + offline RL in JAX/Flax. See README.md and docs/DESIGN.md."""

__version__ = "0.1.0"
