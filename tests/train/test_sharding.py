"""opal_jax.train.sharding in an ordinary (one-device) process, plus the 4-device suite
(test_sharding_multidevice.py) run in a subprocess that starts JAX with 4 fake CPU devices."""

import argparse
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from opal_jax.errors import ConfigError
from opal_jax.train import sharding
from opal_jax.train.loop import TrainConfig, train
from tests.train import toy_learner as toy

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.parametrize("text, expect", [("1", 1), ("4", 4), (" 8 ", 8), ("all", None), ("ALL", None),
                                          (None, None), (2, 2)])
def test_parse_devices(text, expect):
    assert sharding.parse_devices(text) == expect


@pytest.mark.parametrize("bad", ["0", "-1", "two", "", "1.5", 0, True])
def test_parse_devices_rejects(bad):
    with pytest.raises(ConfigError, match="--devices"):
        sharding.parse_devices(bad)


def test_device_flags():
    parser = argparse.ArgumentParser()
    sharding.add_device_arguments(parser)
    args = parser.parse_args([])
    assert args.devices == 1 and args.distributed is False
    assert parser.parse_args(["--devices", "all"]).devices is None
    assert parser.parse_args(["--devices", "3"]).devices == 3
    with pytest.raises(SystemExit):  # argparse reports the ConfigError's message and exits 2
        parser.parse_args(["--devices", "zero"])
    # the default never makes a mesh and never initialises jax.distributed
    assert sharding.mesh_from_flags(args.devices, runs=4, distributed=args.distributed) is None


@pytest.mark.parametrize("runs, devices, shape", [(1, 4, (1, 4)), (4, 4, (4, 1)), (2, 4, (2, 2)),
                                                  (3, 4, (1, 4)), (8, 4, (4, 1)), (6, 4, (2, 2)),
                                                  (5, 1, (1, 1)), (4, 8, (4, 2))])
def test_mesh_shape_for(runs, devices, shape):
    assert sharding.mesh_shape_for(runs, devices) == shape


def test_make_mesh_one_device_and_errors():
    m = sharding.make_mesh(1, runs=3)
    assert m.axis_names == ("seeds", "data") and dict(m.shape) == {"seeds": 1, "data": 1}
    assert all(t == jax.sharding.AxisType.Auto for t in m.axis_types)
    assert sharding.describe(None) == "one device (no mesh)"
    assert sharding.describe(m).startswith("seeds=1 x data=1 over 1 ")
    n = jax.device_count()
    with pytest.raises(ConfigError, match="visible"):
        sharding.make_mesh(n + 1)
    with pytest.raises(ConfigError, match="multiply"):
        sharding.make_mesh(1, shape=(2, 1))
    with pytest.raises(ConfigError, match="sizes"):
        sharding.make_mesh(1, shape=(1,))
    with pytest.raises(ConfigError, match="give shape"):
        sharding.make_mesh(1, axes=("x",))
    assert sharding.make_mesh(1, axes=("x",), shape=(1,)).axis_names == ("x",)


def test_shard_batch_without_mesh_is_identity():
    batch = {"x": np.ones((4, 3), np.float32), "w": np.float32(1.0)}
    assert sharding.shard_batch(batch) is batch
    out = jax.jit(sharding.shard_batch)(batch)  # traced, still no mesh: nothing inserted
    text = jax.jit(sharding.shard_batch).lower(batch).as_text()
    assert "sharding_constraint" not in text and "@Sharding" not in text
    np.testing.assert_array_equal(out["x"], batch["x"])


def test_one_device_mesh_runs_the_sharded_path_bit_identically():
    """--devices 1 on one GPU takes the no-mesh path; this is the sharded path on one device."""
    data, _ = toy.make_data()
    cfg = TrainConfig(num_steps=100, log_every=50, progress=False)

    def step_fn(state, data, key):  # toy step whose batch goes through the hook
        return toy.step_fn(state, sharding.shard_batch(data), key)

    plain = train(toy.init_fn, step_fn, data, cfg, seeds=[0, 1])
    meshed = train(toy.init_fn, step_fn, data, cfg, seeds=[0, 1], mesh=sharding.make_mesh(1, runs=2))
    np.testing.assert_array_equal(np.asarray(meshed.state.w), np.asarray(plain.state.w))
    assert meshed.state.w.sharding.spec == P("seeds")
    assert [r["loss"] for r in meshed.history] == [r["loss"] for r in plain.history]


@pytest.mark.timeout(560)
def test_four_device_suite_in_subprocess():
    """Runs tests/train/test_sharding_multidevice.py where JAX starts with 4 CPU devices."""
    flags = os.environ.get("XLA_FLAGS", "")
    env = {
        **os.environ,
        # 4 fake devices; low optimisation: these tests compile far more than they compute
        "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false "
                     "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
        "OPAL_JAX_MULTIDEVICE": "1",  # there, too few devices is an error, not a skip
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/train/test_sharding_multidevice.py"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=540,  # generous: 8 helpers may share 2 cores
    )
    assert proc.returncode == 0, f"4-device suite failed:\n{proc.stdout[-6000:]}\n{proc.stderr[-3000:]}"
    assert " passed" in proc.stdout and "skipped" not in proc.stdout, proc.stdout[-2000:]


def test_benchmark_command_rejects_bad_flags(capsys):
    with pytest.raises(SystemExit):
        sharding.main(["--steps", "10", "--log-every", "10"])  # no chunk left to time
    assert "--steps must be >= 2 * --log-every" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sharding.main(["--devices", "none"])
    with pytest.raises(ConfigError, match="visible"):
        sharding.main(["--devices", str(jax.device_count() + 1), "--learner", "cql", "--hidden", "4",
                       "--batch-size", "4", "--steps", "2", "--log-every", "1"])
