"""Per-environment / per-method defaults of `python -m opal_jax offline`.

`preset(env, method)` returns the settings a run uses for every flag the user did not pass.
Two families:

* `antmaze-*`: the paper's protocol sized for one GPU call (<= 9 min incl. data generation):
  OPAL at the paper's size (H = 200, 4-layer bi-GRU, c = 10, dim z = 8), CQL with the paper's
  learning rates (policy 3e-5, Q 3e-4, primitive 3e-4) and CQL(H) with Lagrange tau = 5 and
  reward r - 1 for CQL+OPAL; flat CQL with the public antmaze recipe (JaxCQL / Cal-QL: policy
  lr 1e-4, min-Q weight 5, Lagrange gap 0.8, max-target backup, reward 10 r - 5); IQL with its
  paper's antmaze settings (tau 0.9, beta 10, r - 1). Update counts are below the papers' 1e6 so the
  whole pipeline fits one call; raise `--num-updates` when time allows.
* `pointmaze-*`: a CPU-sized version (small networks, few thousand updates) for `make demo`
  and the smoke tests.
"""

from __future__ import annotations

METHODS = ("cql_opal", "cql", "iql", "bc", "cql_opal_c1")

# Settings shared by every method of a family.
_COMMON = {
    "antmaze": dict(
        num_transitions=1_000_000, eval_episodes=100, eval_every=50_000, num_updates=200_000,
        batch_size=256, actor_hidden=(256, 256, 256), critic_hidden=(256, 256, 256), discount=0.99,
        pretrain_updates=20_000, pretrain_batch=256, pretrain_hidden=200, pretrain_gru_layers=4,
        finetune_updates=10_000, finetune_batch=256, primitive_lr=3e-4, c=10, latent_dim=8,
        log_every=1000),
    "pointmaze": dict(
        num_transitions=20_000, eval_episodes=100, eval_every=2_000, num_updates=4_000,
        batch_size=128, actor_hidden=(128, 128), critic_hidden=(128, 128), discount=0.99,
        pretrain_updates=1_500, pretrain_batch=64, pretrain_hidden=64, pretrain_gru_layers=1,
        finetune_updates=500, finetune_batch=128, primitive_lr=3e-4, c=10, latent_dim=8,
        log_every=100),
}

# CQL+OPAL's reward is r - 1 per low-level step (was 10 r - 5 until 2026-12-16): on the demo's data,
# 6 seeds on one set of primitives each, r - 1 reached 90.0 +- 7.2 % success against 73.5 +- 22.3 %
# with 10 r - 5 (79.7 against 20.7 % at half the updates), while flat CQL did not care (37.0 against
# 36.3 %); `bash experiments/cpu/reward_shaping.sh`, docs/RESULTS.md "Reward shaping".
_CQL_OPAL = dict(actor_lr=3e-5, critic_lr=3e-4, cql_weight=5.0, target_gap=5.0, lagrange=True,
                 max_target_backup=True, bc_steps=0, actor_bc_weight=0.0, reward_scale=1.0, reward_shift=-1.0,
                 z_bound="tanh", z_mode="mean")
_CQL = dict(actor_lr=1e-4, critic_lr=3e-4, cql_weight=5.0, target_gap=0.8, lagrange=True,
            max_target_backup=True, bc_steps=10_000, actor_bc_weight=0.0, reward_scale=10.0,
            reward_shift=-5.0)
_IQL = dict(actor_lr=3e-4, critic_lr=3e-4, expectile=0.9, beta=10.0, reward_scale=1.0, reward_shift=-1.0,
            actor_hidden=(256, 256), critic_hidden=(256, 256))
_BC = dict(actor_lr=3e-4, actor_hidden=(256, 256))

_METHOD = {
    "antmaze": {"cql_opal": _CQL_OPAL, "cql_opal_c1": {**_CQL_OPAL, "c": 1}, "cql": _CQL, "iql": _IQL,
                "bc": {**_BC, "num_updates": 100_000}},
    # CPU: a shorter BC warm-up, faster policy learning, smaller nets
    "pointmaze": {"cql_opal": {**_CQL_OPAL, "actor_lr": 1e-4}, "cql_opal_c1": {**_CQL_OPAL, "actor_lr": 1e-4, "c": 1},
                  "cql": {**_CQL, "bc_steps": 500}, "iql": {**_IQL, "actor_hidden": (128, 128),
                                                             "critic_hidden": (128, 128)},
                  "bc": {**_BC, "actor_hidden": (128, 128)}},
}


def family(env: str) -> str:
    return "antmaze" if str(env).startswith("antmaze") else "pointmaze"


def preset(env: str, method: str) -> dict:
    """Defaults for (env, method); keys are `OfflineConfig` field names."""
    fam = family(env)
    if method not in METHODS:
        from opal_jax.errors import ConfigError

        raise ConfigError(f"unknown method {method!r}; choose one of {METHODS}")
    return {**_COMMON[fam], **_METHOD[fam][method]}
