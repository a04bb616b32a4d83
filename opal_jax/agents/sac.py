"""Soft actor-critic (Haarnoja et al. 2018) on raw actions or on OPAL latents, plus its online loop.

Learner (pure; vmappable over seeds and the numeric leaves of `SACHParams`):
  twin Q with Polyak targets, a learned temperature alpha with target entropy -dim(action), and a
  tanh-Gaussian actor for raw actions in [-1, 1] or a plain Gaussian over z for the latent
  variant (SAC+OPAL, `squash=False`).

KL penalty (paper appendix A.2): with a prior rho(z|s) given, the reward of a transition from s is
  r - kl_weight * KL(pi_psi(.|s) || rho(.|s))      (analytic Gaussian KL, current actor)
so Q estimates the penalised return; the actor loss gets the same `kl_weight * KL` at s, the
part of the penalty that depends on the actor at the state it acts in (Q's copy is a constant
in z and carries no gradient).

Transitions carry their own `discount` (gamma for a flat env, gamma^k from
`LatentActionWrapper` for k low-level steps), so one learner serves both action spaces. Time-outs
are not terminals: `terminal = done * (1 - truncation)` and the stored `next_obs` is the real
last observation, so targets bootstrap through a time limit.

Online loop: a replay buffer that is a pure pytree (`buffer_init/add/sample`, Flashbax-style),
and `make_online_fns(...) -> (init_fn, step_fn)` in the learner contract of `train/loop.py`:
one step = one action in every vectorised env, auto-reset, then `updates_per_step` SAC updates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from opal_jax.errors import ConfigError
from opal_jax.nets.actors import GaussianActor, PolicyDist
from opal_jax.nets.critics import QEnsemble, ensemble_min
from opal_jax.nets.distributions import gaussian_kl

# prior_fn(obs) -> (mean, log_std) of rho(z | s), parameters closed over (frozen primitives).
PriorFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]


# ------------------------------------------------------------------------------ learner


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC settings (shapes and widths: closed over by jit)."""

    obs_dim: int
    """Observation size."""
    action_dim: int
    """Action size (dim z for the latent variant)."""
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Actor MLP widths (paper appendix B: task policy 3x256)."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Q MLP widths (rlkit's standard SAC)."""
    num_qs: int = 2
    """Size of the Q ensemble; the target takes the minimum."""
    squash: bool = True
    """tanh-Gaussian actor (raw actions in [-1, 1]); False: Gaussian over z (latent SAC)."""
    action_scale: float = 1.0
    """Actions are action_scale * tanh(u) when squashed."""
    batch_size: int = 256
    """Transitions per update."""
    target_entropy: float | None = None
    """Temperature target; None: -action_dim."""
    learn_alpha: bool = True
    """Tune alpha towards `target_entropy`; False keeps it at `SACHParams.init_alpha`."""

    def __post_init__(self):
        for name in ("obs_dim", "action_dim", "num_qs", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"SACConfig.{name} must be a positive int, got {v!r}")
        if not self.action_scale > 0:
            raise ConfigError(f"SACConfig.action_scale must be > 0, got {self.action_scale}")

    @property
    def entropy_target(self) -> float:
        return -float(self.action_dim) if self.target_entropy is None else float(self.target_entropy)

    def actor(self) -> GaussianActor:
        return GaussianActor(self.action_dim, hidden=tuple(self.actor_hidden), squash=self.squash,
                             action_scale=self.action_scale)

    def critic(self) -> QEnsemble:
        return QEnsemble(hidden=tuple(self.critic_hidden), num_qs=self.num_qs)


@struct.dataclass
class SACHParams:
    """Tunable leaves (vmappable). Paper appendix B: policy and Q learning rates 3e-4."""

    actor_lr: Any = 3e-4
    critic_lr: Any = 3e-4
    alpha_lr: Any = 3e-4
    tau: Any = 0.005
    """Polyak rate of the target critics."""
    init_alpha: Any = 1.0
    """Initial temperature (and the fixed one when `learn_alpha=False`)."""
    kl_weight: Any = 0.0
    """Weight of KL(pi(.|s) || rho(.|s)) in the reward; used only when a prior is given."""
    reward_scale: Any = 1.0


@struct.dataclass
class SACState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    hparams: SACHParams
    steps: jax.Array


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    discount: jax.Array
    """Discount to next_obs: gamma (flat) or gamma^k (k low-level steps of one latent action)."""
    terminal: jax.Array
    """1.0 where the episode really ended (not a time-out): no bootstrap."""
    next_obs: jax.Array


def _adam(lr):
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


def init(key: jax.Array, cfg: SACConfig, hparams: SACHParams | None = None) -> SACState:
    hp = SACHParams() if hparams is None else hparams
    hp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hp)
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, cfg.obs_dim))
    act = jnp.zeros((1, cfg.action_dim))
    actor_params = cfg.actor().init(k_actor, obs)
    critic_params = cfg.critic().init(k_critic, obs, act)
    log_alpha = jnp.log(hp.init_alpha)
    return SACState(
        actor_params=actor_params, critic_params=critic_params,
        target_critic_params=jax.tree.map(jnp.copy, critic_params), log_alpha=log_alpha,
        actor_opt=_adam(hp.actor_lr).init(actor_params),
        critic_opt=_adam(hp.critic_lr).init(critic_params),
        alpha_opt=_adam(hp.alpha_lr).init(log_alpha),
        hparams=hp, steps=jnp.zeros((), jnp.int32))


def policy_dist(cfg: SACConfig, actor_params: Any, obs: jax.Array) -> PolicyDist:
    return cfg.actor().apply(actor_params, obs)


def act(cfg: SACConfig, actor_params: Any, obs: jax.Array, key: jax.Array,
        deterministic: bool = False) -> jax.Array:
    dist = policy_dist(cfg, actor_params, obs)
    return dist.mode() if deterministic else dist.sample(key)


def kl_to_prior(dist: PolicyDist, prior_mean: jax.Array, prior_log_std: jax.Array) -> jax.Array:
    """Analytic KL(pi(.|s) || rho(.|s)) of two diagonal Gaussians (the latent actor is unsquashed).
    pi's action is scale * u with u ~ N(mean, std), i.e. N(scale * mean, scale * std); the scale
    is a leaf and may be traced, so it enters the formula instead of being checked."""
    if dist.squash:
        raise ConfigError("the KL penalty needs the Gaussian latent actor (SACConfig(squash=False))")
    return gaussian_kl(dist.scale * dist.mean, dist.log_std + jnp.log(dist.scale), prior_mean, prior_log_std)


def penalised_reward(reward: jax.Array, dist: PolicyDist, prior_fn: PriorFn | None, obs: jax.Array,
                     kl_weight: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(r - kl_weight * KL(pi(.|s) || rho(.|s)), KL); the KL is 0 without a prior."""
    if prior_fn is None:
        return reward, jnp.zeros_like(reward)
    kl = kl_to_prior(dist, *prior_fn(obs))
    return reward - kl_weight * kl, kl


def update(state: SACState, batch: Transition, key: jax.Array, cfg: SACConfig,
           prior_fn: PriorFn | None = None) -> tuple[SACState, dict]:
    """One SAC update (critic, then actor and temperature) on `batch`."""
    hp = state.hparams
    actor, critic = cfg.actor(), cfg.critic()
    k_next, k_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    # Critic: soft target with the current actor at s' and the minimum of the target twins.
    next_dist = actor.apply(state.actor_params, batch.next_obs)
    next_a, next_logp = next_dist.sample_and_log_prob(k_next)
    next_q = ensemble_min(critic.apply(state.target_critic_params, batch.next_obs, next_a))
    here = actor.apply(state.actor_params, batch.obs)
    reward, kl_data = penalised_reward(hp.reward_scale * batch.reward, here, prior_fn, batch.obs, hp.kl_weight)
    target = reward + batch.discount * (1.0 - batch.terminal) * (next_q - alpha * next_logp)
    target = jax.lax.stop_gradient(target)

    def critic_loss(params):
        q = critic.apply(params, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum(jnp.square(q - target), axis=0)), q

    (c_loss, q), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic_params)
    c_updates, critic_opt = _adam(hp.critic_lr).update(c_grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    def actor_loss(params):
        dist = actor.apply(params, batch.obs)
        a, logp = dist.sample_and_log_prob(k_pi)
        q_pi = ensemble_min(critic.apply(critic_params, batch.obs, a))
        _, kl = penalised_reward(jnp.zeros_like(logp), dist, prior_fn, batch.obs, hp.kl_weight)
        return jnp.mean(alpha * logp - q_pi + hp.kl_weight * kl), (logp, kl)

    (a_loss, (logp, kl)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor_params)
    a_updates, actor_opt = _adam(hp.actor_lr).update(a_grads, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, a_updates)

    entropy = -jnp.mean(jax.lax.stop_gradient(logp))
    if cfg.learn_alpha:
        def alpha_loss(log_alpha):
            return log_alpha * (entropy - cfg.entropy_target)

        al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha)
        al_update, alpha_opt = _adam(hp.alpha_lr).update(al_grad, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, al_update)
    else:
        alpha_opt, log_alpha = state.alpha_opt, state.log_alpha

    target_params = jax.tree.map(lambda t, p: (1.0 - hp.tau) * t + hp.tau * p,
                                 state.target_critic_params, critic_params)
    new = state.replace(actor_params=actor_params, critic_params=critic_params,
                        target_critic_params=target_params, log_alpha=log_alpha, actor_opt=actor_opt,
                        critic_opt=critic_opt, alpha_opt=alpha_opt, steps=state.steps + 1)
    metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "q": jnp.mean(q), "alpha": jnp.exp(log_alpha),
               "entropy": entropy, "kl_prior": jnp.mean(kl), "kl_prior_data": jnp.mean(kl_data)}
    return new, metrics


# ------------------------------------------------------------------------- replay buffer


@struct.dataclass
class ReplayBuffer:
    """A ring buffer of pytrees: every leaf of `data` has leading axis `capacity`."""

    data: Any
    position: jax.Array
    """Next row to write."""
    size: jax.Array
    """Rows filled (<= capacity)."""

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def buffer_init(example: Any, capacity: int) -> ReplayBuffer:
    """An empty buffer for items shaped like `example` (one item, no batch axis)."""
    if capacity < 1:
        raise ConfigError(f"replay buffer capacity must be >= 1, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return ReplayBuffer(data=data, position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def buffer_add(buffer: ReplayBuffer, items: Any) -> ReplayBuffer:
    """Append a batch (leading axis n <= capacity), overwriting the oldest rows once full."""
    cap = buffer.capacity
    n = jax.tree.leaves(items)[0].shape[0]
    if n > cap:
        raise ConfigError(f"adding {n} items to a replay buffer of capacity {cap}")
    idx = (buffer.position + jnp.arange(n)) % cap
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buffer.data, items)
    return buffer.replace(data=data, position=(buffer.position + n) % cap,
                          size=jnp.minimum(buffer.size + n, cap))


def buffer_sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Any:
    """Uniform sample (with replacement) of filled rows. An empty buffer returns row 0 (zeros)."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda d: d[idx], buffer.data)


# --------------------------------------------------------------------------- online loop


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Static settings of online SAC over vectorised envs."""

    num_envs: int = 256
    """Envs stepped in parallel; each loop step adds num_envs transitions."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (of the env SAC acts in: high-level for latents)."""
    learning_starts: int = 10_000
    """Transitions collected with `explore_fn` before the first update."""
    updates_per_step: int = 1
    """SAC updates per loop step (per num_envs transitions)."""
    gamma: float = 0.99
    """Discount of a flat env; an env that reports info['discount'] (latent) supplies its own."""

    def __post_init__(self):
        for name in ("num_envs", "buffer_size", "updates_per_step"):
            if getattr(self, name) < 1:
                raise ConfigError(f"OnlineConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.learning_starts < 0:
            raise ConfigError(f"OnlineConfig.learning_starts must be >= 0, got {self.learning_starts}")


@struct.dataclass
class OnlineState:
    sac: SACState
    buffer: ReplayBuffer
    env_state: Any
    """Batched env state (num_envs)."""
    env_steps: jax.Array
    """Low-level env steps taken so far, all envs together (float32: exact to 1.6e7, then ~1 ulp)."""
    transitions: jax.Array
    """Transitions collected (= env steps for a flat env)."""
    episode_return: jax.Array
    """Per env: undiscounted return of the running episode."""
    recent_return: jax.Array
    """Decayed sum (factor RECENT_DECAY per step) of finished episodes' returns."""
    recent_success: jax.Array
    """Decayed sum of finished episodes' success (metrics['success'] at their last step)."""
    recent_episodes: jax.Array
    """Decayed count of finished episodes: the metrics 'return' and 'success' are the two sums
    over it, an average over the recent episodes that weighs each episode once. (An average
    over steps would weigh a step with one quick success like a step with a thousand
    synchronised time-outs, and report near 100 % for a policy that rarely succeeds.) Until the
    first time-outs, one horizon in, only episodes that ended early count, so the early values
    lean toward quick successes (or quick failures): read learning from the evaluations, or
    from the step's plain counts `finished` / `successes` (and `success_steps`, their summed
    lengths), whose sums over any window give its exact rate. The trainer logs every metric as
    its mean over each `log_every` chunk of steps: a count's row times log_every is the chunk's
    sum, and a row of 'success' holding a time-out step averages it with the steps before it
    (nine steps at 1.0 and one near 0 read 0.90)."""
    episodes: jax.Array


RECENT_DECAY = 0.99
"""Per-step decay of the training-episode statistics (~100 steps of finished episodes)."""


def _where_rows(cond: jax.Array, x: Any, y: Any) -> Any:
    def pick(a, b):
        return jnp.where(cond.reshape(cond.shape + (1,) * (a.ndim - cond.ndim)), a, b)

    return jax.tree.map(pick, x, y)


def make_online_fns(env: Any, sac_cfg: SACConfig, cfg: OnlineConfig, *,
                    hparams: SACHParams | None = None,
                    explore_fn: Callable[[Any, jax.Array, jax.Array], jax.Array] | None = None,
                    env_step_fn: Callable[[Any, Any, jax.Array], Any] | None = None,
                    prior_fn_of: Callable[[Any], PriorFn] | None = None,
                    init_actor_params: Any = None,
                    warmup_with_actor: bool = False) -> tuple[Callable, Callable]:
    """(init_fn(key), step_fn(state, data, key)) for `train/loop.py`.

    env: an unbatched env (EpisodeWrapper'd; `LatentActionWrapper` outside it for latents).
    explore_fn(data, obs, key) -> action for the first `learning_starts` transitions (default:
      uniform in [-1, 1]^action_dim for a squashed actor, N(0, I) for a latent one).
    env_step_fn(data, state, action) -> state: how to step one env given the shared `data`
      (default env.step); the latent env gets the frozen primitive parameters through it.
    prior_fn_of(data) -> prior_fn for the KL penalty (None: no penalty).
    init_actor_params: start the actor from these (SAC+BC), else random.
    warmup_with_actor: the first transitions also come from the actor (an actor initialised by
      BC explores better than uniform noise), `learning_starts` then only delays the updates.
    `data` is the pytree `train` shares across seeds (frozen primitives, or None).
    """
    if sac_cfg.batch_size > cfg.buffer_size:
        raise ConfigError(f"batch_size {sac_cfg.batch_size} exceeds buffer_size {cfg.buffer_size}")
    n = cfg.num_envs
    step_one = env_step_fn if env_step_fn is not None else (lambda data, s, a: env.step(s, a))

    def default_explore(data, obs, key):
        shape = obs.shape[:-1] + (sac_cfg.action_dim,)
        if sac_cfg.squash:
            return sac_cfg.action_scale * jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)
        return jax.random.normal(key, shape)

    explore = explore_fn if explore_fn is not None else default_explore

    def init_fn(key):
        k_sac, k_env = jax.random.split(key)
        sac = init(k_sac, sac_cfg, hparams)
        if init_actor_params is not None:
            sac = sac.replace(actor_params=init_actor_params,
                              actor_opt=_adam(sac.hparams.actor_lr).init(init_actor_params))
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, n))
        example = Transition(obs=jnp.zeros(sac_cfg.obs_dim), action=jnp.zeros(sac_cfg.action_dim),
                             reward=jnp.zeros(()), discount=jnp.zeros(()), terminal=jnp.zeros(()),
                             next_obs=jnp.zeros(sac_cfg.obs_dim))
        zero = jnp.zeros((), jnp.float32)
        return OnlineState(sac=sac, buffer=buffer_init(example, cfg.buffer_size), env_state=env_state,
                           env_steps=zero, transitions=zero, episode_return=jnp.zeros(n),
                           recent_return=zero, recent_success=zero, recent_episodes=zero, episodes=zero)

    def step_fn(state: OnlineState, data: Any, key: jax.Array):
        k_act, k_explore, k_reset, k_upd = jax.random.split(key, 4)
        es = state.env_state
        policy_a = policy_dist(sac_cfg, state.sac.actor_params, es.obs).sample(k_act)
        warmup = state.transitions < cfg.learning_starts
        if warmup_with_actor:
            action = policy_a
        else:
            action = jnp.where(warmup, explore(data, es.obs, k_explore), policy_a)

        nxt = jax.vmap(lambda s, a: step_one(data, s, a))(es, action)
        done = nxt.done > 0
        truncation = nxt.info.get("truncation", jnp.zeros_like(nxt.done))
        discount = nxt.info["discount"] if "discount" in nxt.info else jnp.full((n,), cfg.gamma)
        k_steps = nxt.info["low_level_steps"] if "low_level_steps" in nxt.info else jnp.ones((n,), jnp.int32)
        tr = Transition(obs=es.obs, action=action, reward=nxt.reward, discount=discount,
                        terminal=nxt.done * (1.0 - truncation), next_obs=nxt.obs)
        buffer = buffer_add(state.buffer, tr)

        # Auto-reset here rather than with AutoResetWrapper: the transition above needs the real
        # next_obs and the finished step's info (discount, low_level_steps).
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        env_state = _where_rows(done, fresh, nxt)

        ep_ret = state.episode_return + nxt.reward
        success = nxt.metrics.get("success", (nxt.reward > 0).astype(jnp.float32))
        n_done = jnp.sum(done)
        recent_return = RECENT_DECAY * state.recent_return + jnp.sum(jnp.where(done, ep_ret, 0.0))
        recent_success = RECENT_DECAY * state.recent_success + jnp.sum(jnp.where(done, success, 0.0))
        recent_episodes = RECENT_DECAY * state.recent_episodes + n_done
        per_episode = 1.0 / jnp.maximum(recent_episodes, 1e-6)  # 0 / tiny = 0 before any finishes

        prior_fn = prior_fn_of(data) if prior_fn_of is not None else None

        def one_update(sac, k):
            batch = buffer_sample(buffer, jax.random.fold_in(k, 0), sac_cfg.batch_size)
            return update(sac, batch, jax.random.fold_in(k, 1), sac_cfg, prior_fn)

        new_sac, m = jax.lax.scan(one_update, state.sac, jax.random.split(k_upd, cfg.updates_per_step))
        m = jax.tree.map(jnp.mean, m)
        ready = (state.transitions + n >= cfg.learning_starts) & (buffer.size >= sac_cfg.batch_size)
        sac = jax.tree.map(lambda a, b: jnp.where(ready, a, b), new_sac, state.sac)
        m = jax.tree.map(lambda v: jnp.where(ready, v, 0.0), m)

        new_state = state.replace(
            sac=sac, buffer=buffer, env_state=env_state,
            env_steps=state.env_steps + jnp.sum(k_steps).astype(jnp.float32),
            transitions=state.transitions + n, episode_return=jnp.where(done, 0.0, ep_ret),
            recent_return=recent_return, recent_success=recent_success, recent_episodes=recent_episodes,
            episodes=state.episodes + n_done)
        won = done & (success > 0)
        metrics = {**m, "env_steps": new_state.env_steps, "return": recent_return * per_episode,
                   "success": recent_success * per_episode, "reward": jnp.mean(nxt.reward),
                   # plain counts per loop step: over any window of rows, sum(successes) /
                   # sum(finished) is that window's exact per-episode success rate
                   "finished": n_done.astype(jnp.float32), "successes": jnp.sum(won).astype(jnp.float32)}
        if "steps" in nxt.info:  # EpisodeWrapper's count: how long the successful episodes took
            metrics["success_steps"] = jnp.sum(jnp.where(won, nxt.info["steps"], 0)).astype(jnp.float32)
        return new_state, metrics

    return init_fn, step_fn
