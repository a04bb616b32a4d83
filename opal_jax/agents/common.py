"""What the transition learners (BC, IQL, CQL) share: the trainer's step and init functions.

`train/loop.train` wants `step_fn(state, data, key) -> (state, metrics)` and
`init_fn(key[, hparams]) -> state`; for a learner with a pure `update` and `init` they are the
same few lines, kept here once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

from opal_jax.data.relabel import sample_transitions


def transition_step_fn(update: Callable, cfg: Any, *, update_takes_key: bool) -> Callable:
    """`step_fn(state, data, key)`: sample `cfg.batch_size` transitions from `data`, then
    `update(state, batch, cfg)`, or `update(state, batch, key, cfg)` for a stochastic update
    (the key is split: one half samples the batch, the other goes to the update)."""
    from opal_jax.train.sharding import shard_batch

    def step_fn(state, data, key):
        # shard_batch: split the batch over a 'data' mesh axis when the trainer runs on one
        if update_takes_key:
            k_batch, k_update = jax.random.split(key)
            return update(state, shard_batch(sample_transitions(data, k_batch, cfg.batch_size)), k_update, cfg)
        return update(state, shard_batch(sample_transitions(data, key, cfg.batch_size)), cfg)

    return step_fn


def init_fn_with_hparams(init: Callable, cfg: Any, hparams: Any = None) -> Callable:
    """`init_fn(key)` with `hparams` (or the config's defaults when None), or `init_fn(key, hp)`
    for one row of a vmapped hyperparameter sweep."""

    def init_fn(key, hp=None):
        return init(key, cfg, hparams if hp is None else hp)

    return init_fn
