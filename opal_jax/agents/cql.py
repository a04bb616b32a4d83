"""Conservative Q-learning (CQL(H), Kumar et al. 2020) for continuous actions, as pure functions.

One learner serves both uses in the paper:

* **flat CQL** on raw actions in [-1, 1] (`squash=True`, `action_scale=1`), discount gamma;
* **CQL+OPAL** on latent actions z (the `D_hi` transitions of `opal_jax.data.relabel`): the
  "action" is z, the discount is gamma^c (set `hparams.discount`), and the task policy is either
  a tanh-Gaussian bounded to [-z_scale, z_scale] (`squash=True`, `hparams.action_scale=z_scale`)
  or an unbounded Gaussian (`squash=False`); random actions of the CQL regulariser are uniform in
  the box [-action_scale, action_scale] in both cases. The bound is a hyperparameter leaf, so
  seeds whose encoders have different latent ranges train in one vmapped jit, each in its own box.

Pieces (names as in the CQL paper / its public JAX code):
  actor    SAC tanh-Gaussian policy; loss  temp * log pi(a|s) - min_i Q_i(s, a),  a ~ pi
           (or temp * log pi - log pi(a_data|s) during `bc_steps` warm-up steps), plus
           `actor_bc_weight` * mean|Q| * ||mode pi(s) - a_data||^2 (TD3+BC's normalised BC term;
           0 = off), which keeps the policy near the data's actions at the data's states
  temp     entropy temperature, learned towards `target_entropy` (default -dim a)
  critic   twin Q, polyak target nets, TD target r + (1 - d) * discount * min_i Q'_i(s', a'),
           a' ~ pi(s') (optionally the max over `num_cql_actions` samples: max-target backup)
  CQL(H)   w * (T logsumexp_a Q(s, a) / T - Q(s, a_data)) estimated with importance-corrected
           random, current-state and next-state policy actions; with `lagrange` the weight is
           alpha' * w and alpha' is learned so that the gap stays at `target_gap`, never below
           `alpha_floor` (the paper's 0.001).

Static settings are `CQLConfig` (shapes, widths, switches); every number one might sweep is a
leaf of `CQLHparams` inside the state, so `train/loop.py` can vmap runs over seeds and
hyperparameters in one jit.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from opal_jax.agents.common import init_fn_with_hparams, transition_step_fn
from opal_jax.data.relabel import Transitions
from opal_jax.errors import ConfigError
from opal_jax.nets.actors import GaussianActor, PolicyDist
from opal_jax.nets.critics import QEnsemble, ensemble_min


@dataclasses.dataclass(frozen=True)
class CQLConfig:
    """Static CQL settings (hashable, closed over by the jitted update)."""

    obs_dim: int
    """Dimension of the state input."""
    action_dim: int
    """Dimension of the action (dim a for flat CQL, dim z for CQL+OPAL)."""
    actor_hidden: Sequence[int] = (256, 256, 256)
    """Task-policy MLP (paper: 3 x 256)."""
    critic_hidden: Sequence[int] = (256, 256, 256)
    """Q-network MLP."""
    num_qs: int = 2
    """Number of Q networks (twin Q)."""
    squash: bool = True
    """tanh-squashed policy bounded to [-action_scale, action_scale] (`CQLHparams.action_scale`);
    False: unbounded Gaussian."""
    batch_size: int = 256
    """Transitions per update."""
    num_cql_actions: int = 10
    """Sampled actions per state for each of: random, current-state and next-state policy."""
    lagrange: bool = True
    """Learn alpha' against `target_gap` (CQL(H) with Lagrange); False: fixed weight `cql_weight`."""
    max_target_backup: bool = False
    """TD target = max over `num_cql_actions` policy samples of min_i Q'_i (antmaze practice)."""
    backup_entropy: bool = False
    """Subtract temp * log pi(a'|s') in the TD target (CQL's offline default: off)."""
    importance_sample: bool = True
    """Importance-correct the logsumexp samples by their proposal densities (CQL(H))."""
    learn_temperature: bool = True
    """Learn the entropy temperature; False keeps it at `hparams.init_temperature`."""
    target_entropy: float | None = None
    """Entropy target of the temperature loss; None = -action_dim."""
    bc_steps: int = 0
    """Warm-up: the actor maximises log pi(a_data|s) instead of Q for this many updates."""

    def __post_init__(self):
        if self.obs_dim < 1 or self.action_dim < 1:
            raise ConfigError(f"obs_dim and action_dim must be >= 1, got {self.obs_dim}, {self.action_dim}")
        if self.batch_size < 1 or self.num_cql_actions < 1 or self.num_qs < 1:
            raise ConfigError("batch_size, num_cql_actions and num_qs must be >= 1")


@struct.dataclass
class CQLHparams:
    """Tunable numbers (pytree leaves; vmappable)."""

    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 3e-4
    alpha_prime_lr: float = 3e-4
    discount: float = 0.99
    """gamma for flat CQL; gamma^c for CQL+OPAL (one high-level step = c env steps)."""
    polyak: float = 0.005
    """Target-network step size."""
    cql_weight: float = 5.0
    """w in w * (logsumexp - Q_data); the fixed alpha when `lagrange` is off."""
    target_gap: float = 5.0
    """Lagrange threshold tau: alpha' grows while w * gap > tau."""
    alpha_floor: float = 1e-3
    """alpha' never drops below this (paper: 0.001)."""
    alpha_prime_max: float = 1e6
    init_alpha_prime: float = 1.0
    init_temperature: float = 1.0
    cql_temperature: float = 1.0
    """T of the logsumexp."""
    reward_scale: float = 1.0
    reward_shift: float = 0.0
    """Per-step reward shaping r' = scale * r + shift (antmaze practice: 10, -5 or 1, -1)."""
    action_scale: float = 1.0
    """Bound of the action box (1 for raw actions, z_scale for latents); must be > 0."""
    actor_bc_weight: float = 0.0
    """Weight of the actor's BC term, ||mode pi(s) - a_data||^2 (summed over action dims) times
    the batch's mean |Q(s, a_pi)| (no gradient), as TD3+BC normalises it (its alpha = 2.5 is a
    weight of 0.4). 0 (the default) = plain CQL."""


@struct.dataclass
class CQLState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_temperature: jnp.ndarray
    log_alpha_prime: jnp.ndarray
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    temperature_opt: optax.OptState
    alpha_prime_opt: optax.OptState
    hparams: CQLHparams
    step: jnp.ndarray


def networks(cfg: CQLConfig) -> tuple[GaussianActor, QEnsemble]:
    """The actor (unit bound: `policy` applies `hparams.action_scale`) and the twin critics."""
    actor = GaussianActor(cfg.action_dim, tuple(cfg.actor_hidden), squash=cfg.squash)
    return actor, QEnsemble(tuple(cfg.critic_hidden), cfg.num_qs)


def policy(actor: GaussianActor, actor_params, obs: jax.Array, action_scale) -> PolicyDist:
    """pi(a|s) in the box [-action_scale, action_scale] (`action_scale` may be traced)."""
    return actor.apply(actor_params, obs).replace(scale=action_scale)


def _adam() -> optax.GradientTransformation:
    # The learning rate lives in the optimiser state so it can be a traced, vmapped leaf.
    return optax.inject_hyperparams(optax.adam)(learning_rate=0.0)


def _with_lr(opt_state, lr):
    hp = dict(opt_state.hyperparams)
    hp["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return opt_state._replace(hyperparams=hp)


def init(key: jax.Array, cfg: CQLConfig, hparams: CQLHparams | None = None) -> CQLState:
    hparams = CQLHparams() if hparams is None else hparams
    if isinstance(hparams.action_scale, (int, float)) and not hparams.action_scale > 0:
        raise ConfigError(f"CQLHparams.action_scale must be > 0, got {hparams.action_scale}")
    actor, critic = networks(cfg)
    k_a, k_c = jax.random.split(key)
    obs = jnp.zeros((1, cfg.obs_dim), jnp.float32)
    act = jnp.zeros((1, cfg.action_dim), jnp.float32)
    actor_params = actor.init(k_a, obs)
    critic_params = critic.init(k_c, obs, act)
    log_temp = jnp.log(jnp.asarray(hparams.init_temperature, jnp.float32))
    log_ap = jnp.log(jnp.asarray(hparams.init_alpha_prime, jnp.float32))
    opt = _adam()
    return CQLState(
        actor_params=actor_params, critic_params=critic_params,
        target_critic_params=jax.tree.map(jnp.copy, critic_params),
        log_temperature=log_temp, log_alpha_prime=log_ap,
        actor_opt=_with_lr(opt.init(actor_params), hparams.actor_lr),
        critic_opt=_with_lr(opt.init(critic_params), hparams.critic_lr),
        temperature_opt=_with_lr(opt.init(log_temp), hparams.temperature_lr),
        alpha_prime_opt=_with_lr(opt.init(log_ap), hparams.alpha_prime_lr),
        hparams=hparams, step=jnp.zeros((), jnp.int32))


def shaped_rewards(hp, batch: Transitions) -> jnp.ndarray:
    """sum_t gamma^t (scale * r_t + shift) = scale * R + shift * sum_t gamma^t (exact per-step
    shaping of a relabelled c-step reward; for c = 1 simply scale * r + shift)."""
    return hp.reward_scale * batch.rewards + hp.reward_shift * batch.discount_sum


def _q_min(critic, params, obs, act):
    return ensemble_min(critic.apply(params, obs, act))


def update(state: CQLState, batch: Transitions, key: jax.Array, cfg: CQLConfig) -> tuple[CQLState, dict]:
    """One CQL update on `batch`; all gradients are taken at the pre-update parameters."""
    actor, critic = networks(cfg)
    hp = state.hparams
    n, B, da = cfg.num_cql_actions, batch.observations.shape[0], cfg.action_dim
    k_pi, k_next, k_rand, k_cur, k_nxt = jax.random.split(key, 5)
    obs, act, next_obs = batch.observations, batch.actions, batch.next_observations
    temp = jnp.exp(state.log_temperature)
    target_entropy = -float(da) if cfg.target_entropy is None else float(cfg.target_entropy)

    # --- actor and temperature -------------------------------------------------------------
    def actor_loss_fn(actor_params):
        dist = policy(actor, actor_params, obs, hp.action_scale)
        a_pi, logp = dist.sample_and_log_prob(k_pi)
        q_pi = _q_min(critic, state.critic_params, obs, a_pi)
        objective = jnp.where(state.step < cfg.bc_steps, dist.log_prob(act), q_pi)
        q_norm = jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi)))
        bc_sq = jnp.sum(jnp.square(dist.mode() - act), axis=-1)
        return jnp.mean(temp * logp - objective + hp.actor_bc_weight * q_norm * bc_sq), (logp, jnp.mean(bc_sq))

    (actor_loss, (logp_pi, actor_bc_sq)), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)

    def temp_loss_fn(log_temp):
        return -log_temp * jnp.mean(jax.lax.stop_gradient(logp_pi) + target_entropy)

    temp_loss, temp_grad = jax.value_and_grad(temp_loss_fn)(state.log_temperature)
    if not cfg.learn_temperature:
        temp_grad = jnp.zeros_like(temp_grad)

    # --- TD target ---------------------------------------------------------------------------
    next_dist = policy(actor, state.actor_params, next_obs, hp.action_scale)
    if cfg.max_target_backup:
        keys = jax.random.split(k_next, n)
        a_next, logp_next = jax.vmap(next_dist.sample_and_log_prob)(keys)  # (n, B, da), (n, B)
        q_next = jax.vmap(lambda a: _q_min(critic, state.target_critic_params, next_obs, a))(a_next)
        best = jnp.argmax(q_next, axis=0)  # (B,)
        q_target = jnp.take_along_axis(q_next, best[None], axis=0)[0]
        logp_next = jnp.take_along_axis(logp_next, best[None], axis=0)[0]
    else:
        a_next, logp_next = next_dist.sample_and_log_prob(k_next)
        q_target = _q_min(critic, state.target_critic_params, next_obs, a_next)
    if cfg.backup_entropy:
        q_target = q_target - temp * logp_next
    rewards = shaped_rewards(hp, batch)
    y = jax.lax.stop_gradient(rewards + (1.0 - batch.dones) * hp.discount * q_target)

    # --- CQL(H) proposal actions (no gradient to the actor) ----------------------------------
    cur_dist = policy(actor, state.actor_params, obs, hp.action_scale)
    a_cur, logp_cur = jax.vmap(cur_dist.sample_and_log_prob)(jax.random.split(k_cur, n))  # (n,B,da)
    a_nxt, logp_nxt = jax.vmap(next_dist.sample_and_log_prob)(jax.random.split(k_nxt, n))
    a_rand = jax.random.uniform(k_rand, (n, B, da), minval=-hp.action_scale, maxval=hp.action_scale)
    log_uniform = -da * jnp.log(2.0 * hp.action_scale)
    a_cur, a_nxt = jax.lax.stop_gradient(a_cur), jax.lax.stop_gradient(a_nxt)
    logp_cur, logp_nxt = jax.lax.stop_gradient(logp_cur), jax.lax.stop_gradient(logp_nxt)
    alpha_prime = jnp.clip(jnp.exp(state.log_alpha_prime), hp.alpha_floor, hp.alpha_prime_max)
    cql_scale = alpha_prime if cfg.lagrange else 1.0

    # The data actions and the 3n proposals go through the critics in ONE apply ((1 + 3n) B
    # rows, one matmul per layer): the update is launch-bound at batch 256, so fewer, larger
    # kernels are faster than four applies of the same networks.
    acts = jnp.concatenate([act[None], a_rand, a_cur, a_nxt], axis=0)  # (1 + 3n, B, da)
    obs_rep = jnp.broadcast_to(obs, (1 + 3 * n,) + obs.shape)

    def critic_loss_fn(critic_params):
        q_all = critic.apply(critic_params, obs_rep, acts)  # (nq, 1 + 3n, B)
        q_data = q_all[:, 0]  # (nq, B)
        td_loss = jnp.sum(jnp.mean(jnp.square(q_data - y), axis=-1))
        q_rand, q_cur, q_nxt = (jnp.swapaxes(q_all[:, 1 + i * n:1 + (i + 1) * n], 1, 2) for i in range(3))  # (nq, B, n)
        if cfg.importance_sample:
            cat = jnp.concatenate([q_rand - log_uniform, q_nxt - logp_nxt.T[None], q_cur - logp_cur.T[None]],
                                  axis=-1)
        else:
            cat = jnp.concatenate([q_rand, q_data[..., None], q_nxt, q_cur], axis=-1)
        T = hp.cql_temperature
        lse = T * jax.nn.logsumexp(cat / T, axis=-1)  # (nq, B)
        gap = jnp.mean(lse - q_data, axis=-1)  # (nq,)
        if cfg.lagrange:
            cql_loss = jnp.sum(cql_scale * (hp.cql_weight * gap - hp.target_gap))
        else:
            cql_loss = jnp.sum(hp.cql_weight * gap)
        aux = {"q_data": jnp.mean(q_data), "q_rand": jnp.mean(q_rand), "q_policy": jnp.mean(q_cur),
               "td_loss": td_loss, "cql_gap": jnp.mean(gap)}
        return td_loss + cql_loss, (aux, gap)

    (critic_loss, (aux, gap)), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
        state.critic_params)

    # alpha' rises while the weighted gap exceeds the threshold; its loss sees the unclipped
    # exp(log alpha') so it can come back up after touching the floor.
    def alpha_prime_loss_fn(log_ap):
        return -jnp.mean(jnp.exp(log_ap) * (hp.cql_weight * jax.lax.stop_gradient(gap) - hp.target_gap))

    ap_loss, ap_grad = jax.value_and_grad(alpha_prime_loss_fn)(state.log_alpha_prime)
    if not cfg.lagrange:
        ap_grad = jnp.zeros_like(ap_grad)

    # --- apply -------------------------------------------------------------------------------
    opt = _adam()

    def step_opt(params, grads, opt_state, lr):
        opt_state = _with_lr(opt_state, lr)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    actor_params, actor_opt = step_opt(state.actor_params, actor_grads, state.actor_opt, hp.actor_lr)
    critic_params, critic_opt = step_opt(state.critic_params, critic_grads, state.critic_opt, hp.critic_lr)
    log_temp, temp_opt = step_opt(state.log_temperature, temp_grad, state.temperature_opt, hp.temperature_lr)
    log_ap, ap_opt = step_opt(state.log_alpha_prime, ap_grad, state.alpha_prime_opt, hp.alpha_prime_lr)
    # Keep log alpha' in a range where exp() stays finite and the floor is reachable quickly.
    log_ap = jnp.clip(log_ap, math.log(1e-6), math.log(1e6))
    target = optax.incremental_update(critic_params, state.target_critic_params, hp.polyak)

    new_state = state.replace(
        actor_params=actor_params, critic_params=critic_params, target_critic_params=target,
        log_temperature=log_temp, log_alpha_prime=log_ap, actor_opt=actor_opt, critic_opt=critic_opt,
        temperature_opt=temp_opt, alpha_prime_opt=ap_opt, step=state.step + 1)
    metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "temperature": temp,
               "alpha_prime": alpha_prime, "entropy": -jnp.mean(logp_pi), "target_q": jnp.mean(y),
               "temp_loss": temp_loss, "alpha_prime_loss": ap_loss, "actor_bc_sq": actor_bc_sq, **aux}
    return new_state, metrics


def make_step_fn(cfg: CQLConfig) -> Callable:
    """`step_fn(state, data, key)` for `train/loop.train`: one update on a sampled batch."""
    return transition_step_fn(update, cfg, update_takes_key=True)


def make_init_fn(cfg: CQLConfig, hparams: CQLHparams | None = None) -> Callable:
    """`init_fn(key)` (or `init_fn(key, hparams)` for hyperparameter sweeps)."""
    return init_fn_with_hparams(init, cfg, hparams)


def policy_fn(cfg: CQLConfig, deterministic: bool = True) -> Callable:
    """`act(state, obs, key) -> action` of the task policy (the mode when deterministic)."""
    actor, _ = networks(cfg)

    def act(state: CQLState, obs: jnp.ndarray, key: jax.Array) -> jnp.ndarray:
        dist = policy(actor, state.actor_params, obs, state.hparams.action_scale)
        return dist.mode() if deterministic else dist.sample(key)

    return act


def q_values(state: CQLState, cfg: CQLConfig, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """min_i Q_i(s, a) of the online critics."""
    _, critic = networks(cfg)
    return _q_min(critic, state.critic_params, obs, action)
