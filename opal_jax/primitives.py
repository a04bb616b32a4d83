"""`Primitives`: what OPAL pretraining hands to every downstream phase.

The OPAL config plus the encoder, primitive-policy (decoder) and prior parameters, as one pytree
(the config is a static field), so it can be passed into jitted/vmapped code. Saved as a
directory: `config.json` (the `OPALConfig` fields) and `params.msgpack` (flax serialisation).

The free functions below are pure and jittable; downstream code (relabelling, CQL+OPAL, BC+OPAL,
SAC+OPAL, the latent-action env wrapper) calls them instead of touching the networks directly:

    z = encode(prim, obs_seq, act_seq)                # posterior mean  (..., dz)
    z = encode(prim, obs_seq, act_seq, key=key)       # posterior sample
    a = decode(prim, obs, z)                          # primitive policy mode (..., da)
    a = decode(prim, obs, z, key=key)                 # a sample
    mu, log_std = prior(prim, s0)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from opal_jax.agents import opal as _opal
from opal_jax.agents.opal import OPALConfig
from opal_jax.errors import CheckpointError
from opal_jax.nets.distributions import DiagGaussian

_FORMAT = "opal_jax.primitives/1"


def _read_saved(path: str) -> tuple[OPALConfig, dict]:
    """The config and the raw flax state dict of the primitives saved at `path` (what `load`
    restores onto the networks and `file_fingerprint` hashes)."""
    for name in ("config.json", "params.msgpack"):
        if not os.path.exists(os.path.join(path, name)):
            raise CheckpointError(f"{path} is not a saved Primitives directory: {os.path.join(path, name)} is missing")
    config, params_path = Primitives.load_config(path), os.path.join(path, "params.msgpack")
    with open(params_path, "rb") as f:
        try:  # a truncated or overwritten file: msgpack's errors are ValueErrors
            raw = serialization.msgpack_restore(f.read())
        except (ValueError, TypeError) as e:
            raise CheckpointError(f"{params_path} is not a readable parameter file ({e}); save the primitives again") from e
    if not isinstance(raw, dict):
        raise CheckpointError(f"{params_path} holds a {type(raw).__name__}, not the networks' parameters")
    return config, raw


def _digest(config: OPALConfig, state_dict: dict) -> str:
    """sha1 of the config and of every array of a flax state dict (leaves in jax's sorted-key
    order, so a checkpoint restored in another key order gives the same digest)."""
    h = hashlib.sha1(json.dumps(dataclasses.asdict(config), sort_keys=True).encode())
    for path, leaf in jax.tree_util.tree_flatten_with_path(state_dict)[0]:
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


@struct.dataclass
class Primitives:
    """OPAL's learned primitives: `params = {'encoder', 'decoder', 'prior'}` and their config."""

    params: dict
    config: OPALConfig = struct.field(pytree_node=False)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str) -> str:
        """Write `path/config.json` and `path/params.msgpack`; returns `path`."""
        os.makedirs(path, exist_ok=True)
        meta = {"format": _FORMAT, "config": dataclasses.asdict(self.config)}
        with open(os.path.join(path, "config.json"), "w") as f:
            json.dump(meta, f, indent=1)
        with open(os.path.join(path, "params.msgpack"), "wb") as f:
            f.write(serialization.to_bytes(jax.device_get(self.params)))
        return path

    @staticmethod
    def load_config(path: str) -> OPALConfig:
        """The OPALConfig of the primitives saved at `path` (its config.json), without their weights."""
        cfg_path = os.path.join(path, "config.json")
        if not os.path.exists(cfg_path):
            raise CheckpointError(f"{path} is not a saved Primitives directory: {cfg_path} is missing")
        with open(cfg_path) as f:
            try:
                meta = json.load(f)
            except ValueError as e:
                raise CheckpointError(f"{cfg_path} is not valid JSON ({e})") from e
        if meta.get("format") != _FORMAT:
            raise CheckpointError(f"{cfg_path}: unknown format {meta.get('format')!r}, expected {_FORMAT!r}")
        return OPALConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items()})

    @classmethod
    def load(cls, path: str) -> Primitives:
        config, raw = _read_saved(path)
        cfg_path, params_path = os.path.join(path, "config.json"), os.path.join(path, "params.msgpack")
        template = jax.eval_shape(lambda: _opal.init_params(jax.random.key(0), config))
        try:
            params = serialization.from_state_dict(template, raw)
            shapes_ok = jax.tree.all(jax.tree.map(lambda t, x: t.shape == jnp.shape(x), template, params))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{params_path} does not match the networks of {cfg_path}: {e}") from e
        if not shapes_ok:
            raise CheckpointError(f"{params_path}: parameter shapes do not match {cfg_path}")
        return cls(params=jax.tree.map(jnp.asarray, params), config=config)

    def fingerprint(self) -> str:
        """A digest of the config and weights: equal to `file_fingerprint` of the directory `save`
        writes, and different for any other weights. Run dirs record it, so a run resumes only
        onto the primitives it started with (a path can be overwritten with other primitives)."""
        return _digest(self.config, serialization.to_state_dict(jax.device_get(self.params)))

    @staticmethod
    def file_fingerprint(path: str) -> str:
        """`fingerprint` of the primitives saved at `path`, read from its files without loading
        the networks."""
        return _digest(*_read_saved(path))

    @classmethod
    def from_state(cls, state: _opal.OPALState, config: OPALConfig) -> Primitives:
        return cls(params=state.params, config=config)

    # Methods return distribution parameters, like `opal_jax.agents.opal.encode/prior` (what
    # data/relabel.py calls); the free functions below return samples/means/actions.
    def encode(self, obs_seq, act_seq, mask=None):
        """q(z | tau) -> (mu, log_std), each (..., dz)."""
        return _opal.encode(self.params, self.config, obs_seq, act_seq, mask)

    def prior(self, s0):
        """rho(z | s0) -> (mu, log_std)."""
        return _opal.prior(self.params, self.config, s0)

    def decode(self, obs, z, key: jax.Array | None = None):
        """pi(a | s, z): mode, or a sample with `key`."""
        return _opal.primitive_action(self.params, self.config, obs, z, key)

    @property
    def decode_fn(self):
        """decode_fn(decoder_params, obs, z, key) -> action, the signature envs/hierarchical.py
        takes (decoder parameters passed separately so a fine-tuned copy can be swapped in)."""
        cfg = self.config
        return lambda p, obs, z, key=None: _opal.primitive_action({"decoder": p}, cfg, obs, z, key)

    @property
    def decoder_params(self):
        return self.params["decoder"]

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    @property
    def c(self) -> int:
        return self.config.c


# ---------------------------------------------------------------------- pure functions

def encoder_distribution(prim: Primitives, obs_seq, act_seq, mask=None) -> DiagGaussian:
    """q(z | tau) for windows (..., c, ds), (..., c, da)."""
    return _opal.encoder_dist(prim.params, prim.config, obs_seq, act_seq, mask)


def encode(prim: Primitives, obs_seq, act_seq, mask=None, key: jax.Array | None = None):
    """Latent of each window: the posterior mean, or a sample from q(z | tau) if `key` is given."""
    q = encoder_distribution(prim, obs_seq, act_seq, mask)
    return q.mean if key is None else q.sample(key)


def decode(prim: Primitives, obs, z, key: jax.Array | None = None):
    """Action of the primitive policy pi(a | s, z): its mode, or a sample if `key` is given."""
    return _opal.primitive_action(prim.params, prim.config, obs, z, key)


def decode_mode(prim: Primitives, obs, z, key: jax.Array | None = None):
    """The mode of pi(a | s, z) whatever `key`: a `decode_fn(params, obs, z, key)` for
    envs/hierarchical.py with the whole Primitives as params, for hierarchical policies whose
    randomness comes from the task policy alone (online SAC+OPAL, prior-driven episodes)."""
    del key
    return decode(prim, obs, z)


def action_log_prob(prim: Primitives, obs, z, actions):
    """log pi(a | s, z) (e.g. for fine-tuning the decoder with latent-conditioned BC)."""
    return _opal.action_log_prob(prim.params, prim.config, obs, z, actions)


def prior_distribution(prim: Primitives, s0) -> DiagGaussian:
    return _opal.prior_dist(prim.params, prim.config, s0)


def prior(prim: Primitives, s0):
    """rho(z | s0) -> (mu, log_std)."""
    p = prior_distribution(prim, s0)
    return p.mean, p.log_std


def sample_prior(prim: Primitives, s0, key: jax.Array):
    return prior_distribution(prim, s0).sample(key)


def project_to_prior(prim: Primitives, s0, z, radius: float):
    """z pulled onto the prior's trust region {z : |(z - mu(s0)) / sigma(s0)| <= radius}, mu and
    sigma those of rho(z | s0): a z inside is returned unchanged, one outside is moved along the
    line to mu onto the boundary. Keeps a task policy's latents where the primitives have data
    (off the demos, a BC task policy extrapolates to latents the prior deems unlikely)."""
    mu, log_std = prior(prim, s0)
    u = (z - mu) / jnp.exp(log_std)
    norm = jnp.linalg.norm(u, axis=-1, keepdims=True)
    scale = jnp.minimum(1.0, radius / jnp.maximum(norm, 1e-12))
    return mu + scale * (z - mu)


def with_decoder_params(prim: Primitives, decoder_params: Any) -> Primitives:
    """A copy whose primitive policy is replaced (after latent-conditioned BC fine-tuning)."""
    return prim.replace(params={**prim.params, "decoder": decoder_params})
