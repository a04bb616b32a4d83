"""OPAL learner: objective, masking, static/tunable config, and its runs through train/loop.py
(compiles once, seed i of a vmapped sweep == solo seed i, resume == uninterrupted)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.agents import opal
from opal_jax.data import Dataset, all_windows
from opal_jax.errors import ConfigError
from opal_jax.nets.distributions import ClippedGaussian
from opal_jax.train.loop import TrainConfig, train, unstack

CFG = opal.OPALConfig(obs_dim=3, act_dim=2, c=3, latent_dim=4, hidden=16, gru_layers=1, batch_size=8)


def _dataset(n_ep=6, length=12, seed=0):
    rng = np.random.default_rng(seed)
    eps = [{"observations": rng.normal(size=(length, 3)).astype(np.float32),
            "actions": np.clip(rng.normal(scale=0.7, size=(length, 2)), -1, 1).astype(np.float32)}
           for _ in range(n_ep)]
    return Dataset.from_episodes(eps)


def _batch(seed=0, n=8):
    w = all_windows(_dataset(seed=seed), CFG.c)
    return jax.tree.map(lambda x: jnp.asarray(x)[:n], w)


# Eager flax calls dispatch op by op (slow on the shared CPUs): jit what the tests call.
_init = jax.jit(opal.init, static_argnums=1)
_evaluate = jax.jit(opal.evaluate, static_argnums=1)


def test_loss_is_nll_plus_beta_kl_and_matches_manual_computation():
    state = _init(jax.random.key(0), CFG, opal.OPALHParams(lr=1e-3, beta=0.37))
    batch, key = _batch(), jax.random.key(1)

    @jax.jit
    def both(params, hparams, batch):
        loss, m = opal.loss_fn(params, CFG, hparams, batch, key)
        # manual: same z sample, decoder log-probs of every step, analytic KL to the prior
        mu, log_std = opal.encode(params, CFG, batch.observations, batch.actions, batch.mask)
        z = mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
        z_seq = jnp.repeat(z[:, None], CFG.c, axis=1)
        lp = opal.action_log_prob(params, CFG, batch.observations, z_seq, batch.actions)
        pm, pls = opal.prior(params, CFG, batch.observations[:, 0])
        kl = jnp.sum(pls - log_std + 0.5 * (jnp.exp(2 * (log_std - pls)) + ((mu - pm) / jnp.exp(pls)) ** 2 - 1), -1)
        return loss, m, -lp.sum(1).mean(), kl.mean()

    loss, m, nll, kl = both(state.params, state.hparams, batch)
    assert float(loss) == pytest.approx(float(m["nll"] + 0.37 * m["kl"]), rel=1e-5)
    assert float(m["nll"]) == pytest.approx(float(nll), rel=1e-5)
    assert float(m["kl"]) == pytest.approx(float(kl), rel=1e-4)


def test_masked_steps_do_not_count():
    state = _init(jax.random.key(0), CFG)
    batch = _batch()
    mask = batch.mask.at[:, 2].set(0.0).at[0, 1].set(0.0)
    masked = batch.replace(mask=mask)
    garbage = masked.replace(actions=masked.actions.at[:, 2].set(0.99).at[0, 1].set(-1.0),
                             observations=masked.observations.at[:, 2].set(50.0))
    a = _evaluate(state, CFG, masked)
    b = _evaluate(state, CFG, garbage)
    for k in ("nll", "kl"):
        assert float(a[k]) == pytest.approx(float(b[k]), rel=1e-6, abs=1e-6)

    # the NLL is the sum over real steps only
    @jax.jit
    def log_probs(params):
        mu, _ = opal.encode(params, CFG, batch.observations, batch.actions, mask)
        return opal.action_log_prob(params, CFG, batch.observations, jnp.repeat(mu[:, None], 3, 1), batch.actions)

    lp = log_probs(state.params)
    assert float(a["nll"]) == pytest.approx(float(-(lp * mask).sum(1).mean()), rel=1e-5)
    assert float(a["nll_per_step"]) == pytest.approx(float(-(lp * mask).sum() / mask.sum()), rel=1e-5)


def test_update_reduces_loss_and_lr_is_a_traced_leaf():
    batch = _batch()
    states = jax.jit(jax.vmap(lambda k, lr: opal.init(k, CFG, opal.OPALHParams(lr=lr, beta=0.1))))(
        jax.random.split(jax.random.key(0), 2), jnp.asarray([0.0, 3e-3]))
    before = jax.tree.map(np.asarray, states.params)  # the initial weights (no second init to compile)
    step = jax.jit(jax.vmap(lambda s, k: opal.update(s, batch, k, CFG)))
    first = None
    for i in range(60):
        states, m = step(states, jax.random.split(jax.random.key(i), 2))
        first = m["loss"] if first is None else first
    chex_equal = jax.tree.map(lambda a, b: np.array_equal(a[0], b[0]), states.params, before)
    assert all(jax.tree.leaves(chex_equal))  # lr = 0 leaves run 0 untouched
    assert float(m["loss"][1]) < float(first[1]) - 1.0  # lr 3e-3 run fits the batch
    assert int(states.step[1]) == 60


def test_autoregressive_and_tanh_variants_train_finite():
    batch = _batch()
    for cfg in (opal.OPALConfig(**{**CFG.__dict__, "autoregressive": True}),
                opal.OPALConfig(**{**CFG.__dict__, "action_dist": "tanh", "grad_clip": 1.0})):
        state = _init(jax.random.key(0), cfg)
        batch_b = batch.replace(actions=batch.actions.at[:, 0, 0].set(1.0))  # saturated action
        state, m = jax.jit(opal.update, static_argnums=3)(state, batch_b, jax.random.key(1), cfg)
        assert all(np.isfinite(float(v)) for v in m.values())
        a = opal.primitive_action(state.params, cfg, batch.observations[:, 0], jnp.zeros((8, 4)), jax.random.key(2))
        assert a.shape == (8, 2) and np.all(np.abs(np.asarray(a)) <= 1.0)


def test_decoder_obs_from_hides_the_leading_state_dims_from_the_primitive_policy_only():
    cfg = opal.OPALConfig(**{**CFG.__dict__, "decoder_obs_from": 1})
    params = _init(jax.random.key(0), cfg).params
    assert params["decoder"]["trunk"]["hidden_0"]["kernel"].shape[0] == 2 + 4  # obs[1:] and z
    obs, z, a = jnp.asarray([[0.5, -0.2, 0.7]]), jnp.full((1, 4), 0.3), jnp.asarray([[0.1, -0.4]])
    moved = obs.at[:, 0].add(5.0)  # only the hidden dimension changes
    for f in (lambda o: opal.primitive_action(params, cfg, o, z), lambda o: opal.action_log_prob(params, cfg, o, z, a)):
        np.testing.assert_array_equal(np.asarray(f(obs)), np.asarray(f(moved)))
        assert not np.allclose(np.asarray(f(obs)), np.asarray(f(obs.at[:, 1].add(5.0))))
    assert not np.allclose(opal.prior(params, cfg, obs)[0], opal.prior(params, cfg, moved)[0])  # the prior sees it
    state, m = jax.jit(opal.update, static_argnums=3)(_init(jax.random.key(0), cfg), _batch(), jax.random.key(1), cfg)
    assert all(np.isfinite(float(v)) for v in m.values())
    for bad in (-1, 3, True, 1.0):
        with pytest.raises(ConfigError, match="decoder_obs_from"):
            opal.OPALConfig(**{**CFG.__dict__, "decoder_obs_from": bad})


def test_decoder_size_sets_only_the_primitive_policys_layers_and_old_configs_keep_the_paper_decoder():
    wide = opal.OPALConfig(**{**CFG.__dict__, "decoder_hidden": 24, "decoder_layers": 3})
    params = _init(jax.random.key(0), wide).params
    trunk = params["decoder"]["trunk"]
    assert sorted(trunk) == ["hidden_0", "hidden_1", "hidden_2"]
    assert [trunk[f"hidden_{i}"]["kernel"].shape for i in range(3)] == [(3 + 4, 24), (24, 24), (24, 24)]
    assert params["prior"]["mlp"]["hidden_0"]["kernel"].shape == (3, 16)  # the prior keeps H
    paper = _init(jax.random.key(0), CFG).params["decoder"]["trunk"]  # the defaults: 2 x H, as before
    assert [paper[k]["kernel"].shape for k in sorted(paper)] == [(3 + 4, 16), (16, 16)]
    state, m = jax.jit(opal.update, static_argnums=3)(_init(jax.random.key(0), wide), _batch(), jax.random.key(1), wide)
    assert all(np.isfinite(float(v)) for v in m.values())
    for name, bad in (("decoder_hidden", 0), ("decoder_hidden", 2.5), ("decoder_layers", 0), ("decoder_layers", None)):
        with pytest.raises(ConfigError, match=name):
            opal.OPALConfig(**{**CFG.__dict__, name: bad})


def test_autoregressive_policy_is_causal_over_action_dims():
    cfg = opal.OPALConfig(obs_dim=3, act_dim=3, c=3, latent_dim=4, hidden=16, gru_layers=1, autoregressive=True)
    net = opal.decoder_net(cfg)
    params = opal.init_params(jax.random.key(0), cfg)["decoder"]
    obs, z = jnp.ones((3,)), jnp.ones((4,)) * 0.3

    def means(a):
        d = net.apply({"params": params}, obs, z, a, method=net._teacher_forced)
        assert isinstance(d, ClippedGaussian)
        return d.mean

    jac = np.asarray(jax.jacobian(means)(jnp.asarray([0.1, -0.2, 0.3])))
    assert np.allclose(np.triu(jac), 0.0)  # dim i's law depends only on a_<i
    assert np.abs(jac[1, 0]) > 0 and np.abs(jac[2, 1]) > 0
    # greedy decoding is consistent with teacher forcing on its own output
    mode = net.apply({"params": params}, obs, z, method=net.mode)
    np.testing.assert_allclose(np.asarray(means(mode)).clip(-1, 1), np.asarray(mode), atol=1e-6)


def test_bad_config_and_batch_raise_clear_errors():
    with pytest.raises(ConfigError, match="latent_dim"):
        opal.OPALConfig(obs_dim=3, act_dim=2, latent_dim=0)
    with pytest.raises(ConfigError, match="action_dist"):
        opal.OPALConfig(obs_dim=3, act_dim=2, action_dist="beta")
    with pytest.raises(ConfigError, match="action_low"):
        opal.OPALConfig(obs_dim=3, act_dim=2, action_low=(-1.0,))
    state = _init(jax.random.key(0), CFG)
    with pytest.raises(ConfigError, match="obs_dim=3"):
        _evaluate(state, CFG, _batch().replace(observations=jnp.zeros((8, 3, 5))))


def test_array_bounds_become_tuples_and_one_config_builds_one_step_fn():
    """A list or array bound is stored as a tuple of floats, so the config hashes; the memoised
    builders then return the same step/init function for equal configs (train/loop's jit memo
    reuses its compilation) and another one for another config."""
    a = opal.OPALConfig(obs_dim=3, act_dim=2, action_low=np.array([-1.0, -2.0]), action_high=[1, 2])
    assert a.action_low == (-1.0, -2.0) and a.action_high == (1.0, 2.0)
    b = opal.OPALConfig(obs_dim=3, act_dim=2, action_low=(-1.0, -2.0), action_high=(1.0, 2.0))
    assert hash(a) == hash(b) and opal.make_step_fn(a) is opal.make_step_fn(b)
    assert opal.make_init_fn(a) is opal.make_init_fn(b)
    assert opal.make_step_fn(dataclasses.replace(b, batch_size=7)) is not opal.make_step_fn(b)
    with pytest.raises(ConfigError, match="action_high"):
        opal.OPALConfig(obs_dim=3, act_dim=2, action_high=np.ones(3))
    with pytest.raises(ConfigError, match="action_low must be a float"):
        opal.OPALConfig(obs_dim=3, act_dim=2, action_low="low")


# ------------------------------------------------------------------ through train/loop.py

TRACES = {"n": 0}


def _counting_step_fn(cfg):
    inner = opal.make_step_fn(cfg)

    def step_fn(state, data, key):
        TRACES["n"] += 1
        return inner(state, data, key)

    return step_fn


def _run(seeds, num_steps=20, run_dir=None, log_every=5):
    data = _dataset().to_device(CFG.c)
    return train(lambda k: opal.init(k, CFG), _counting_step_fn(CFG), data,
                 TrainConfig(num_steps=num_steps, log_every=log_every, progress=False), seeds=seeds,
                 run_dir=run_dir)


SEEDS = [0, 1, 2, 3]


@pytest.fixture(scope="module")
def sweep():
    TRACES["n"] = 0
    result = _run(SEEDS)
    result.traces = TRACES["n"]
    return result


def test_vmapped_seeds_equal_solo_runs_and_compile_once(sweep):
    assert sweep.traces == 1  # 4 chunks of 5 updates, 4 seeds: one trace
    solo = _run([2])
    a, b = unstack(sweep.state, 2).params, unstack(solo.state, 0).params
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-5, atol=2e-6), a, b)
    p0, p1 = unstack(sweep.state, 0).params, unstack(sweep.state, 1).params
    assert not np.allclose(p0["prior"]["head"]["mean"]["kernel"], p1["prior"]["head"]["mean"]["kernel"])


def test_resume_equals_uninterrupted_run(tmp_path, sweep):
    run_dir = str(tmp_path / "run")
    first = _run(SEEDS, num_steps=10, run_dir=run_dir)
    assert first.resumed_from == 0
    second = _run(SEEDS, num_steps=20, run_dir=run_dir)
    assert second.resumed_from == 10
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)),
                 second.state.params, sweep.state.params)
    assert int(second.state.step[0]) == 20


def test_project_to_prior_keeps_inner_latents_and_moves_outer_ones_onto_the_boundary():
    from opal_jax import primitives as P

    cfg = opal.OPALConfig(obs_dim=3, act_dim=2, c=4, latent_dim=2, hidden=8, gru_layers=1)
    prim = P.Primitives(opal.init(jax.random.PRNGKey(0), cfg).params, cfg)
    s = jnp.array([[0.1, -0.2, 0.3], [1.0, 0.5, -1.0]])
    mu, log_std = P.prior(prim, s)
    sd = jnp.exp(log_std)
    inside = mu + sd * jnp.array([[0.6, 0.0], [-1.2, 1.2]])  # radii 0.6, 1.7 < 2
    np.testing.assert_allclose(P.project_to_prior(prim, s, inside, 2.0), inside, rtol=1e-6)
    outside = mu + sd * jnp.array([[6.0, -8.0], [0.0, 3.0]])  # radii 10 and 3 -> 2
    np.testing.assert_allclose(P.project_to_prior(prim, s, outside, 2.0),
                               mu + sd * jnp.array([[1.2, -1.6], [0.0, 2.0]]), rtol=1e-5, atol=1e-6)
