"""The README's Python examples ("Your own data") run as written, on a tiny random dataset, with
only their step counts and network widths shrunk for the CPU (each substitution must find its
text: an example that changes fails here until this test is updated with it)."""

from __future__ import annotations

import os
import re

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SHRINK = [
    ("num_updates=2000)", "num_updates=100, hidden=16, progress=False)"),
    ("lagrange=False)", "lagrange=False, actor_hidden=(32,), critic_hidden=(32,), batch_size=64)"),
    ("TrainConfig(num_steps=10000)", "TrainConfig(num_steps=100, progress=False)"),
]


def readme_examples() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    section = text[text.index("### Your own data"):text.index("## Layout")]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2, "the section holds the pretraining and the CQL+OPAL examples"
    code = "\n".join(blocks)
    for old, new in SHRINK:
        assert code.count(old) == 1, old
        code = code.replace(old, new)
    return code


def test_readme_examples_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    n = 600
    env = {"obs": rng.normal(size=(n, 4)).astype(np.float32),
           "act": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
           "rew": (rng.uniform(size=n) < 0.05).astype(np.float32),
           "term": np.zeros(n, bool), "tout": np.arange(n) % 100 == 99}
    exec(compile(readme_examples(), "README.md", "exec"), env)

    from opal_jax.data import load_dataset
    from opal_jax.primitives import Primitives

    assert load_dataset("data/mine.hdf5").observations.shape == (n, 4)
    assert env["batch"].actions.shape == (50, 10, 2)
    prim, saved = env["primitives"], Primitives.load("runs/my_primitives")
    z, a = np.asarray(env["z"]), np.asarray(env["a"])
    assert z.shape == (1, prim.latent_dim) and np.all(np.abs(z) <= env["z_scale"] + 1e-6)
    assert a.shape == (1, 2) and np.all(np.isfinite(a))
    np.testing.assert_allclose(np.asarray(saved.decode(env["obs"][:1], z)), a, rtol=1e-5, atol=1e-6)
    # one high-level transition per window start, its discount gamma^c, both seeds trained
    assert env["d_hi"].observations.shape[0] == env["d_hi"].actions.shape[0] > 0
    assert env["hp"].discount == 0.99 ** prim.c
    assert {row["run"] for row in env["result"].history if "q_data" in row} == {0, 1, 2, 3}
    assert all(np.isfinite(row["q_data"]) for row in env["result"].history if "q_data" in row)
