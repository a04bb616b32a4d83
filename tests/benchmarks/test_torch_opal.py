"""The PyTorch reference computes the same loss and gradients as opal_jax.agents.opal given the
same parameters and the same reparameterisation noise (so the speed ratio compares like with
like). Needs torch next to jax (the GPU image has both); skipped where torch is missing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchmarks import torch_opal  # noqa: E402
from opal_jax.agents import opal  # noqa: E402
from opal_jax.data.windows import WindowBatch  # noqa: E402


def test_torch_loss_and_grads_equal_jax():
    # Full float32 matmuls on the JAX side: on a GPU XLA would otherwise use TF32 (~1e-3).
    with jax.default_matmul_precision("highest"):
        _check_torch_equals_jax()


def _check_torch_equals_jax():
    cfg = opal.OPALConfig(obs_dim=5, act_dim=3, c=4, latent_dim=2, hidden=8, gru_layers=2, batch_size=6)
    key = jax.random.key(0)
    params = opal.init_params(key, cfg)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    # Random everything (the heads start at 1% scale, which would hide a wrong head mapping).
    params = jax.tree_util.tree_unflatten(tree, [0.3 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)])
    b, c = cfg.batch_size, cfg.c
    obs = jax.random.normal(jax.random.key(2), (b, c, cfg.obs_dim))
    act = jnp.clip(0.8 * jax.random.normal(jax.random.key(3), (b, c, cfg.act_dim)), -1.0, 1.0)
    mask = jnp.ones((b, c))
    batch = WindowBatch(obs, act, jnp.zeros((b, c)), jnp.zeros((b, c), bool), mask, obs[:, -1])
    z_key = jax.random.key(4)
    (loss, _), grads = jax.value_and_grad(opal.loss_fn, has_aux=True)(params, cfg, opal.OPALHParams(), batch, z_key)
    eps = jax.random.normal(z_key, (b, cfg.latent_dim))  # what DiagGaussian.sample draws

    model = torch_opal.TorchOPAL(cfg.obs_dim, cfg.act_dim, c, cfg.latent_dim, cfg.hidden, cfg.gru_layers)
    torch_opal.load_opal_jax_params(model, params)

    def t(x):
        return torch.as_tensor(np.asarray(x))

    t_loss = model.loss(t(obs), t(act), t(mask), 0.1, eps=t(eps))
    t_loss.backward()
    np.testing.assert_allclose(t_loss.item(), float(loss), rtol=1e-5)
    gru = grads["encoder"]["bigru"]
    np.testing.assert_allclose(model.encoder.gru.weight_hh_l1_reverse.grad.numpy(),
                               np.asarray(gru["layer_1_recurrent_kernel"][1]).T, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(model.encoder.gru.weight_ih_l0.grad.numpy(),
                               np.asarray(gru["layer_0_input_kernel"][:, 0]).T, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(model.decoder.trunk[0].weight.grad.numpy(),
                               np.asarray(grads["decoder"]["trunk"]["hidden_0"]["kernel"]).T, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(model.prior.head.mean.weight.grad.numpy(),
                               np.asarray(grads["prior"]["head"]["mean"]["kernel"]).T, rtol=1e-4, atol=1e-6)


def test_torch_bench_runs_small_on_cpu():
    row = torch_opal.bench(batch=4, num_updates=2, reps=1, warmup=1, hidden=8, gru_layers=1, device="cpu",
                           num_transitions=2000)
    assert row["updates_per_s"] > 0 and np.isfinite(row["final_loss"])
    assert row["windows_per_s"] == pytest.approx(4 * row["updates_per_s"])
