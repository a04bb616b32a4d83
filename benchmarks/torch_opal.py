"""Plain PyTorch OPAL: the reference the JAX pretraining speed is compared with.

The same networks, loss and sizes as `opal_jax.agents.opal` with its defaults (paper appendix B):
- encoder q(z | tau): per-state MLP 2 x H ReLU, concatenated with the actions and the mask
  channel, `nn.GRU(bidirectional=True, num_layers=4, hidden_size=H)` (cuDNN on a GPU), summary
  [forward output at the last step, backward output at the first step], linear heads for
  (mu, log-std) of z;
- primitive policy pi(a | s, z): MLP 2 x H ReLU on [s, z], clipped-Gaussian action likelihood;
- prior rho(z | s0): MLP 2 x H ReLU, Gaussian heads;
- loss mean_B( -sum_t mask_t log pi(a_t | s_t, z) + beta KL(q || rho) ), z reparameterised,
  Adam lr 1e-3. Log-stds go through the same soft clamp to [-5, 2].
Each update samples its batch of windows on the device from a flat dataset, as the JAX step does.
Written the way a PyTorch user would write it (eager, one optimizer step per Python iteration):
that is the reference the issue asks for, not a tuned PyTorch.

    python benchmarks/torch_opal.py --batch 50 --updates 100        # CPU or the GPU if present
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
LOG_2PI = math.log(2.0 * math.pi)
_HEAD_SCALE = 0.01


def bound_log_std(raw: torch.Tensor, low: float = LOG_STD_MIN, high: float = LOG_STD_MAX) -> torch.Tensor:
    x = high - F.softplus(high - raw)
    return low + F.softplus(x - low)


def mlp(d_in: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())


class GaussianHead(nn.Module):
    """Linear heads for mean and bounded log-std, initialised small as in opal_jax.nets.opal."""

    def __init__(self, d_in: int, dim: int):
        super().__init__()
        self.mean, self.log_std = nn.Linear(d_in, dim), nn.Linear(d_in, dim)
        limit = math.sqrt(3.0 * _HEAD_SCALE**2 / ((d_in + dim) / 2))
        for layer in (self.mean, self.log_std):
            nn.init.uniform_(layer.weight, -limit, limit)
            nn.init.zeros_(layer.bias)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mean(h), bound_log_std(self.log_std(h))


class Encoder(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, latent_dim: int, gru_layers: int):
        super().__init__()
        self.hidden = hidden
        self.state_mlp = mlp(obs_dim, hidden)
        self.gru = nn.GRU(hidden + act_dim + 1, hidden, num_layers=gru_layers, bidirectional=True,
                          batch_first=True)
        self.head = GaussianHead(2 * hidden, latent_dim)

    def forward(self, obs, act, mask):
        m = mask.unsqueeze(-1)
        x = torch.cat([self.state_mlp(obs) * m, act * m, m], dim=-1)
        out, _ = self.gru(x)
        summary = torch.cat([out[:, -1, : self.hidden], out[:, 0, self.hidden :]], dim=-1)
        return self.head(summary)


class Decoder(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, latent_dim: int, low=-1.0, high=1.0):
        super().__init__()
        self.trunk = mlp(obs_dim + latent_dim, hidden)
        self.head = GaussianHead(hidden, act_dim)
        self.low, self.high = low, high

    def log_prob(self, obs, z, act, atol: float = 1e-6):
        """Clipped Gaussian: density inside the bounds, tail masses at them (exact, never inf)."""
        mean, log_std = self.head(self.trunk(torch.cat([obs, z], dim=-1)))
        inv_std = torch.exp(-log_std)
        interior = -0.5 * (((act - mean) * inv_std) ** 2 + LOG_2PI) - log_std
        at_low = torch.special.log_ndtr((self.low - mean) * inv_std)
        at_high = torch.special.log_ndtr((mean - self.high) * inv_std)
        lp = torch.where(act <= self.low + atol, at_low, torch.where(act >= self.high - atol, at_high, interior))
        return lp.sum(-1)


class Prior(nn.Module):
    def __init__(self, obs_dim: int, hidden: int, latent_dim: int):
        super().__init__()
        self.trunk = mlp(obs_dim, hidden)
        self.head = GaussianHead(hidden, latent_dim)

    def forward(self, s0):
        return self.head(self.trunk(s0))


def gaussian_kl(mq, lq, mp, lp):
    return (lp - lq + 0.5 * (torch.exp(2.0 * (lq - lp)) + ((mq - mp) * torch.exp(-lp)) ** 2 - 1.0)).sum(-1)


class TorchOPAL(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, c: int = 10, latent_dim: int = 8, hidden: int = 200,
                 gru_layers: int = 4):
        super().__init__()
        self.c, self.latent_dim = c, latent_dim
        self.encoder = Encoder(obs_dim, act_dim, hidden, latent_dim, gru_layers)
        self.decoder = Decoder(obs_dim, act_dim, hidden, latent_dim)
        self.prior = Prior(obs_dim, hidden, latent_dim)

    def loss(self, obs, act, mask, beta: float = 0.1, eps: torch.Tensor | None = None):
        """`eps`: the standard-normal draw of the reparameterised z (fresh if None)."""
        mq, lq = self.encoder(obs, act, mask)
        z = mq + torch.exp(lq) * (torch.randn_like(mq) if eps is None else eps)
        z_seq = z.unsqueeze(1).expand(-1, self.c, -1)
        log_pi = self.decoder.log_prob(obs, z_seq, act)
        nll = -torch.where(mask > 0, log_pi, torch.zeros_like(log_pi)).sum(-1)
        mp, lp = self.prior(obs[:, 0])
        kl = gaussian_kl(mq, lq, mp, lp)
        return (nll + beta * kl).mean()


@torch.no_grad()
def load_opal_jax_params(model: TorchOPAL, params) -> TorchOPAL:
    """Copy `opal_jax.agents.opal` parameters (factorised decoder) into `model`, so a test can
    check that both compute the same loss. flax Dense kernels are (in, out), torch (out, in);
    the fast BiGRU's (D, 2, 3H) / (2, H, 3H) stacks hold torch's r, z, n gate blocks, and torch's
    extra hidden biases of r and z (which flax's GRUCell lacks) are zero."""
    import numpy as np

    def t(x):
        return torch.as_tensor(np.asarray(x, np.float32))

    def dense(layer: nn.Linear, p):
        layer.weight.copy_(t(p["kernel"]).T)
        layer.bias.copy_(t(p["bias"]))

    def head(h: GaussianHead, p):
        dense(h.mean, p["mean"])
        dense(h.log_std, p["log_std"])

    enc, dec, pri = params["encoder"], params["decoder"], params["prior"]
    dense(model.encoder.state_mlp[0], enc["state_mlp"]["hidden_0"])
    dense(model.encoder.state_mlp[2], enc["state_mlp"]["hidden_1"])
    head(model.encoder.head, enc["head"])
    gru, hidden = enc["bigru"], model.encoder.hidden
    for layer in range(model.encoder.gru.num_layers):
        for d, suffix in enumerate(("", "_reverse")):
            sfx = f"l{layer}{suffix}"
            getattr(model.encoder.gru, f"weight_ih_{sfx}").copy_(t(gru[f"layer_{layer}_input_kernel"])[:, d].T)
            getattr(model.encoder.gru, f"bias_ih_{sfx}").copy_(t(gru[f"layer_{layer}_input_bias"])[d])
            getattr(model.encoder.gru, f"weight_hh_{sfx}").copy_(t(gru[f"layer_{layer}_recurrent_kernel"])[d].T)
            b_hh = torch.zeros(3 * hidden)
            b_hh[2 * hidden :] = t(gru[f"layer_{layer}_recurrent_bias"])[d]
            getattr(model.encoder.gru, f"bias_hh_{sfx}").copy_(b_hh)
    dense(model.decoder.trunk[0], dec["trunk"]["hidden_0"])
    dense(model.decoder.trunk[2], dec["trunk"]["hidden_1"])
    head(model.decoder.head, dec["head"])
    dense(model.prior.trunk[0], pri["mlp"]["hidden_0"])
    dense(model.prior.trunk[2], pri["mlp"]["hidden_1"])
    head(model.prior.head, pri["head"])
    return model


def random_dataset(num_transitions: int, obs_dim: int, act_dim: int, episode_len: int, c: int, device,
                   seed: int = 0):
    """Flat random data (float32 states, actions clipped to [-1, 1] like D4RL noise) and the valid
    window starts (windows never cross an episode end)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(num_transitions, obs_dim, generator=g)
    act = torch.clamp(0.6 * torch.randn(num_transitions, act_dim, generator=g), -1.0, 1.0)
    t = torch.arange(num_transitions)
    starts = t[(t % episode_len) <= episode_len - c]
    return obs.to(device), act.to(device), starts.to(device)


def make_update(model: TorchOPAL, opt: torch.optim.Optimizer, obs, act, starts, batch: int, beta: float = 0.1):
    offsets = torch.arange(model.c, device=obs.device)

    def update():
        idx = starts[torch.randint(len(starts), (batch,), device=obs.device)][:, None] + offsets
        o, a = obs[idx], act[idx]
        mask = torch.ones(o.shape[:2], device=obs.device)
        loss = model.loss(o, a, mask, beta)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach()

    return update


def bench(batch: int, num_updates: int, reps: int = 3, warmup: int = 3, obs_dim: int = 29, act_dim: int = 8,
          c: int = 10, latent_dim: int = 8, hidden: int = 200, gru_layers: int = 4, device: str | None = None,
          num_transitions: int = 100_000, seed: int = 0) -> dict:
    """Median updates/s over `reps` timed blocks of `num_updates` updates, after warm-up."""
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(seed)
    # PyTorch's own default lets cuDNN (the GRU) use TF32; allow it for the plain matmuls too so
    # the reference gets the same tensor-core float32 mode XLA uses by default on this GPU.
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    obs, act, starts = random_dataset(num_transitions, obs_dim, act_dim, 1000, c, dev, seed)
    model = TorchOPAL(obs_dim, act_dim, c, latent_dim, hidden, gru_layers).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    update = make_update(model, opt, obs, act, starts, batch)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    for _ in range(warmup):
        update()
    sync()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(num_updates):
            loss = update()
        sync()
        times.append(time.perf_counter() - t0)
    if not math.isfinite(float(loss)):
        raise FloatingPointError(f"torch OPAL loss is {float(loss)}")
    t = statistics.median(times)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    return {"updates_per_s": num_updates / t, "windows_per_s": num_updates * batch / t, "device": name,
            "seconds_per_block": times, "final_loss": float(loss), "torch": torch.__version__}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--hidden", type=int, default=200)
    p.add_argument("--gru-layers", type=int, default=4)
    p.add_argument("--device", default=None)
    a = p.parse_args(argv)
    row = bench(a.batch, a.updates, a.reps, hidden=a.hidden, gru_layers=a.gru_layers, device=a.device)
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
