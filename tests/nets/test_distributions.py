"""Distributions against float64 numpy references, Monte-Carlo checks and normalisation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.nets.distributions import (
    ClippedGaussian,
    DiagGaussian,
    TanhGaussian,
    bound_log_std,
    gaussian_kl,
)


def _np_normal_logpdf(x, m, s):
    return -0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)


def _np_log_Phi(x):
    return np.log(0.5 * np.array([math.erfc(-v / math.sqrt(2.0)) for v in np.ravel(x)])).reshape(np.shape(x))


@pytest.fixture
def params():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(5, 3)).astype(np.float32)
    log_std = rng.uniform(-2, 1, size=(5, 3)).astype(np.float32)
    x = rng.normal(size=(5, 3)).astype(np.float32)
    return mean, log_std, x


def test_diag_gaussian_log_prob_entropy_match_float64(params):
    mean, log_std, x = params
    d = DiagGaussian(jnp.asarray(mean), jnp.asarray(log_std))
    m, s, xx = (np.float64(v) for v in (mean, np.exp(np.float64(log_std)), x))
    ref = _np_normal_logpdf(xx, m, s).sum(-1)
    np.testing.assert_allclose(np.asarray(d.log_prob(x)), ref, rtol=1e-5, atol=1e-5)
    ref_h = (np.log(s) + 0.5 * (1 + np.log(2 * np.pi))).sum(-1)
    np.testing.assert_allclose(np.asarray(d.entropy()), ref_h, rtol=1e-6, atol=1e-6)
    _, lp = d.sample_and_log_prob(jax.random.key(0))
    assert lp.shape == (5,)


def test_analytic_kl_matches_monte_carlo_and_float64():
    rng = np.random.default_rng(1)
    mq, mp = rng.normal(size=(2, 4)).astype(np.float32)
    lq, lp = rng.uniform(-1, 0.5, size=(2, 4)).astype(np.float32)
    q, p = DiagGaussian(jnp.asarray(mq), jnp.asarray(lq)), DiagGaussian(jnp.asarray(mp), jnp.asarray(lp))
    kl = float(q.kl(p))
    sq, sp = np.exp(np.float64(lq)), np.exp(np.float64(lp))
    ref = np.sum(np.log(sp / sq) + (sq ** 2 + (np.float64(mq) - mp) ** 2) / (2 * sp ** 2) - 0.5)
    assert kl == pytest.approx(ref, rel=1e-5)
    z = q.mean + q.std * jax.random.normal(jax.random.key(2), (200_000, 4))
    samples = np.asarray(q.log_prob(z) - p.log_prob(z), np.float64)
    stderr = samples.std() / np.sqrt(samples.size)
    assert abs(samples.mean() - kl) < 4 * stderr
    assert float(q.kl(q)) == pytest.approx(0.0, abs=1e-6)
    assert float(gaussian_kl(q.mean, q.log_std, p.mean, p.log_std)) == pytest.approx(kl)


def test_tanh_gaussian_log_prob_matches_float64_and_normalises(params):
    mean, log_std, _ = params
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.999, 0.999, size=mean.shape).astype(np.float32)
    d = TanhGaussian(jnp.asarray(mean), jnp.asarray(log_std))
    u = np.arctanh(np.float64(a))
    ref = (_np_normal_logpdf(u, np.float64(mean), np.exp(np.float64(log_std))) - np.log(1 - np.float64(a) ** 2)).sum(-1)
    np.testing.assert_allclose(np.asarray(d.log_prob(a)), ref, rtol=2e-4, atol=2e-3)
    # 1-D density integrates to one over (-1, 1) (substitute a = tanh(u), da = (1 - a^2) du)
    d1 = TanhGaussian(jnp.asarray([[0.7]]), jnp.asarray([[-0.3]]))
    uu = np.linspace(-8, 8, 40001)
    dens = np.exp(np.asarray(d1.log_prob_pre_tanh(jnp.asarray(uu, jnp.float32)[:, None]), np.float64)) / np.cosh(uu) ** 2
    assert np.trapezoid(dens, uu) == pytest.approx(1.0, abs=1e-4)


def test_tanh_gaussian_is_finite_at_and_beyond_saturation():
    d = TanhGaussian(jnp.zeros((4, 2)), jnp.full((4, 2), -1.0))
    a = jnp.asarray([[1.0, -1.0], [1.0, 1.0], [0.0, -1.0], [0.9999999, 0.0]])
    lp = d.log_prob(a)
    assert np.all(np.isfinite(np.asarray(lp)))
    g = jax.grad(lambda m: d.replace(mean=m).log_prob(a).sum())(d.mean)
    assert np.all(np.isfinite(np.asarray(g)))
    # large pre-squash values (tanh(u) == 1 in float32): the stable log-det stays exact
    u = jnp.asarray([[12.0, -15.0]])
    lp_u = float(TanhGaussian(jnp.zeros((1, 2)), jnp.zeros((1, 2))).log_prob_pre_tanh(u)[0])
    uu = np.asarray([12.0, -15.0], np.float64)
    ref = np.sum(_np_normal_logpdf(uu, 0.0, 1.0) - (2 * (np.log(2) - np.abs(uu) - np.log1p(np.exp(-2 * np.abs(uu))))))
    assert lp_u == pytest.approx(ref, rel=1e-5)
    x, lps = d.sample_and_log_prob(jax.random.key(0))
    assert np.all(np.abs(np.asarray(x)) <= 1) and np.all(np.isfinite(np.asarray(lps)))


def test_clipped_gaussian_matches_float64_and_has_unit_mass():
    mean = np.asarray([[0.3, -0.8, 1.4]], np.float32)
    log_std = np.asarray([[-0.5, 0.2, -1.0]], np.float32)
    d = ClippedGaussian(jnp.asarray(mean), jnp.asarray(log_std))
    s = np.exp(np.float64(log_std))
    a = np.asarray([[0.1, -1.0, 1.0]], np.float32)
    ref = (_np_normal_logpdf(0.1, 0.3, s[0, 0]) + _np_log_Phi((-1.0 - (-0.8)) / s[0, 1])
           + _np_log_Phi((1.4 - 1.0) / s[0, 2]))
    assert float(d.log_prob(a)[0]) == pytest.approx(float(ref), rel=1e-5)
    # interior density + the two atoms integrate to one, per dimension
    grid = np.linspace(-1 + 1e-7, 1 - 1e-7, 20001, dtype=np.float32)
    for j in range(3):
        dj = ClippedGaussian(jnp.asarray(mean[:, j:j + 1]), jnp.asarray(log_std[:, j:j + 1]))
        dens = np.exp(np.asarray(dj.log_prob(jnp.asarray(grid)[:, None]), np.float64))
        atoms = np.exp(np.asarray(dj.log_prob(jnp.asarray([[-1.0], [1.0]])), np.float64)).sum()
        assert np.trapezoid(dens, grid) + atoms == pytest.approx(1.0, abs=1e-3)
    # far tails stay finite (log_ndtr), and sampled bound frequency matches the atom
    far = ClippedGaussian(jnp.asarray([[40.0]]), jnp.asarray([[-3.0]]))
    assert np.isfinite(float(far.log_prob(jnp.asarray([[-1.0]]))[0]))
    x = np.asarray(ClippedGaussian(jnp.full((100_000, 1), 0.5), jnp.zeros((100_000, 1))).sample(jax.random.key(1)))
    p_high = 0.5 * math.erfc(0.5 / math.sqrt(2))  # P(u >= 1), u ~ N(0.5, 1)
    assert np.mean(x == 1.0) == pytest.approx(p_high, abs=0.005)


def test_bound_log_std_stays_in_bounds_with_live_gradients():
    raw = jnp.asarray([-1e4, -30.0, -6.0, 0.0, 1.0, 3.0, 1e4])
    out = np.asarray(bound_log_std(raw, -5.0, 2.0))
    assert np.all(out >= -5.0) and np.all(out <= 2.0 + 1e-3)
    assert float(bound_log_std(jnp.asarray(-1.5), -5.0, 2.0)) == pytest.approx(-1.5, abs=0.05)
    g = np.asarray(jax.vmap(jax.grad(lambda r: bound_log_std(r, -5.0, 2.0)))(jnp.asarray([-8.0, 0.0, 5.0])))
    assert np.all(g > 0)


def test_reparameterised_sample_gradients():
    def mean_of_samples(m, ls):
        return DiagGaussian(m, ls).sample(jax.random.key(0)).mean()
    gm, gls = jax.grad(mean_of_samples, argnums=(0, 1))(jnp.zeros((1000, 1)), jnp.zeros((1000, 1)))
    np.testing.assert_allclose(np.asarray(gm), 1.0 / 1000, rtol=1e-6)
    assert np.any(np.asarray(gls) != 0)
