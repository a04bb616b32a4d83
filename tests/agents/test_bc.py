"""BC: recovers a linear-Gaussian behaviour policy; latent BC fine-tunes only the decoder."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax.agents import bc
from opal_jax.data.relabel import Transitions, relabel, to_device


def linear_data(n=2000):
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = (0.8 * s + 0.05 * rng.standard_normal((n, 1))).astype(np.float32)
    z = np.zeros(n, np.float32)
    return to_device(Transitions(s, a, z, s, z, z + 1))


def test_bc_recovers_behaviour_mean_and_noise():
    cfg = bc.BCConfig(obs_dim=1, action_dim=1, hidden=(32, 32), batch_size=128, squash=True)

    @functools.partial(jax.jit, static_argnums=(1,))
    def run(data, steps):
        step_fn = bc.make_step_fn(cfg)
        st = bc.init(jax.random.PRNGKey(0), cfg, bc.BCHparams(lr=3e-3))
        return jax.lax.scan(lambda s, i: step_fn(s, data, jax.random.PRNGKey(i)), st, jnp.arange(steps))[0]

    state = run(linear_data(), 1500)
    obs = jnp.array([[-0.5], [0.0], [0.5]])
    np.testing.assert_allclose(bc.policy_fn(cfg)(state, obs, None)[:, 0], [-0.4, 0.0, 0.4], atol=0.05)
    std = jnp.exp(bc.policy_net(cfg).apply(state.params, obs).log_std)
    # pre-tanh std: the noise 0.05 stretched by 1 / (1 - a^2) <= 1.2 at these actions
    assert np.all((0.03 < std) & (std < 0.09)), std


def test_latent_bc_lowers_decoder_nll_and_touches_only_the_decoder():
    from opal_jax.agents import opal
    from opal_jax.data.dataset import Dataset

    rng = np.random.default_rng(1)
    eps = [{"observations": rng.standard_normal((12, 2)).astype(np.float32),
            "actions": np.clip(0.5 * rng.standard_normal((12, 1)), -1, 1).astype(np.float32),
            "timeouts": np.eye(12, dtype=bool)[-1]} for _ in range(4)]
    ds = Dataset.from_episodes(eps)
    cfg = opal.OPALConfig(obs_dim=2, act_dim=1, c=3, latent_dim=2, hidden=8, gru_layers=1)
    params = opal.init(jax.random.PRNGKey(0), cfg).params
    _, d_lo = relabel((params, cfg), ds, 3, 0.99)
    d_lo = to_device(d_lo)
    log_prob = lambda dec, o, z, a: opal.action_log_prob({"decoder": dec}, cfg, o, z, a)
    step = jax.jit(bc.make_latent_step_fn(log_prob, 16))
    state = bc.init_latent(params["decoder"], lr=1e-2)
    full = (d_lo.observations[d_lo.index], d_lo.actions[d_lo.index], d_lo.mask, d_lo.z)
    nll_of = jax.jit(lambda st: bc.latent_update(st, full, log_prob)[1]["nll"])
    nll0 = float(nll_of(state))
    for i in range(60):
        state, _ = step(state, d_lo, jax.random.PRNGKey(i))
    nll1 = float(nll_of(state))
    assert nll1 < nll0 - 0.5
    assert jax.tree.structure(state.params) == jax.tree.structure(params["decoder"])


def test_input_noise_gives_the_regression_dilution_of_a_gaussian_toy():
    """y = x0 + x1 with x ~ N(0, I); noise of std (1, 0) on the inputs makes the best Gaussian
    fit E[y | x0 + e, x1] = (x0 + e) / 2 + x1 with std sqrt(1/2) (x0 | x0 + e is N(x~/2, 1/2))."""
    from opal_jax.nets.actors import GaussianActor

    net = GaussianActor(1, (64, 64), squash=False)
    x = jax.random.normal(jax.random.PRNGKey(0), (8192, 2))
    data = (x, x[:, :1] + x[:, 1:])

    @functools.partial(jax.jit, static_argnums=(0,))
    def fit(noisy):
        step_fn = bc.make_net_step_fn(net, 512, jnp.array([1.0, 0.0]) if noisy else None)
        st = bc.init_net(jax.random.PRNGKey(1), net, 2, 3e-3)
        return jax.lax.scan(lambda s, k: step_fn(s, data, k), st, jax.random.split(jax.random.PRNGKey(2), 3000))[0]

    probe = jnp.array([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    for noisy, want_mean, want_std in ((False, [-1.0, 0.0, 1.0, 1.0], None),
                                       (True, [-0.5, 0.0, 0.5, 1.0], np.sqrt(0.5))):
        dist = net.apply(fit(noisy).params, probe)
        np.testing.assert_allclose(dist.mode()[:, 0], want_mean, atol=0.1)
        if want_std is not None:
            np.testing.assert_allclose(np.exp(dist.log_std[:, 0]), want_std, atol=0.08)
