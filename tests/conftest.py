"""Test-session setup: one persistent XLA compilation cache per pytest session.

Several tests compile the same program twice on purpose (a run, then its resume; a CLI call,
then the same call again). Where the second call reuses the first one's jitted function
(train/loop memoises its jits on the step/init functions, and the builders in experiments/ and
agents/opal.py return the same functions for the same setting: docs/DESIGN.md "Compilation"),
the program is not compiled again at all. Where it builds a new jit of the same code, this cache
serves it (a disk read) only if the new lowering is byte-identical, which JAX does not promise:
its private helper functions may be numbered or deduplicated differently. The cache lives in
pytest's session temp dir, so every session (CI's clean clone included) starts empty and no
test can pass on another session's compiled code. `make test` runs two pytest-xdist workers
with `--dist loadfile`: each worker has its own cache, and the tests of one file (where such
pairs live) stay on one worker.
"""

from __future__ import annotations

import jax
import pytest


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
