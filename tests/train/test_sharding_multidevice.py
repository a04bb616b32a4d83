"""Sharded training on 4 fake CPU devices == the same training on one.

JAX fixes its device count when the backend starts, so these tests need a process started with
XLA_FLAGS=--xla_force_host_platform_device_count=4. tests/train/test_sharding.py runs this module
in such a subprocess; in an ordinary pytest process (one device) it is skipped. To run it alone:

    XLA_FLAGS="--xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false" \
        .venv/bin/python -m pytest -q tests/train/test_sharding_multidevice.py

(test_sharding.py also passes --xla_backend_optimization_level=0: compiling, not running, is
what these tests spend their time on, and both sides of every comparison share the flags.)
"""

import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from opal_jax.errors import ConfigError
from opal_jax.train import sharding
from opal_jax.train.loop import TrainConfig, make_chunk_fn, train
from tests.train import toy_learner as toy

N_DEV = 4
if jax.device_count() < N_DEV:
    if os.environ.get("OPAL_JAX_MULTIDEVICE"):  # the subprocess must not skip silently
        raise RuntimeError(f"expected {N_DEV} devices, JAX sees {jax.device_count()}: XLA_FLAGS not applied")
    pytest.skip(f"needs {N_DEV} devices (run through tests/train/test_sharding.py)", allow_module_level=True)

CFG = TrainConfig(num_steps=100, log_every=25, progress=False)
TOL = dict(rtol=1e-5, atol=1e-6)  # data-parallel sums reduce in another order
TRACES = {"dp": 0}


def make_step(batch_size, hook=True):
    """toy_learner's SGD step with a configurable batch, opting in to data parallelism."""

    def step_fn(state, data, key):
        TRACES["dp"] += 1
        idx = jax.random.randint(key, (batch_size,), 0, data["x"].shape[0])
        batch = {"x": data["x"][idx], "y": data["y"][idx]}
        if hook:
            batch = sharding.shard_batch(batch)

        def loss(w):
            return jnp.mean((batch["x"] @ w - batch["y"]) ** 2)

        value, grad = jax.value_and_grad(loss)(state.w)
        return state.replace(w=state.w - state.lr * grad, step=state.step + 1), {"loss": value}

    return step_fn


DATA, W_TRUE = toy.make_data()
STEPS = {"toy": toy.step_fn, "dp16": make_step(16), "dp50": make_step(50)}
_REFS = {}


def reference(step, seeds):
    """The same training on one device, no mesh (cached: several tests compare against it)."""
    if (step, seeds) not in _REFS:
        _REFS[step, seeds] = train(toy.init_fn, STEPS[step], DATA, CFG, seeds=list(seeds))
    return _REFS[step, seeds]


def mesh(seeds, data):
    return sharding.make_mesh(N_DEV, shape=(seeds, data))


def shard_rows(x):
    """{device id: rows of axis 0 it holds} for a sharded array."""
    return {s.device.id: (s.index[0].start or 0, s.index[0].stop) for s in x.addressable_shards}


def has_x_batch(text, rows):
    """Does the compiled HLO hold a (one run) x (rows) x (3 features) array of x, in any layout?"""
    shapes = {tuple(sorted(int(d) for d in m.split(","))) for m in re.findall(r"f32\[(\d+,\d+,\d+)\]", text)}
    return tuple(sorted((1, rows, 3))) in shapes


def compiled_text(step_fn, m, runs):
    data, _ = toy.make_data()
    chunk = make_chunk_fn(step_fn, 5, mesh=m)
    state = jax.vmap(toy.init_fn)(jax.random.split(jax.random.PRNGKey(0), runs))
    keys = jax.random.split(jax.random.PRNGKey(1), runs)
    with jax.set_mesh(m):
        return chunk.lower(state, data, keys, jnp.int32(0)).compile().as_text()


@pytest.mark.parametrize("step", ["dp16", "dp50"])  # 50 does not divide 4: XLA pads the last shard
def test_data_parallel_update_equals_one_device(step):
    one = reference(step, (0,))
    dp = train(toy.init_fn, STEPS[step], DATA, CFG, seeds=[0], mesh=mesh(1, 4))
    np.testing.assert_allclose(np.asarray(dp.state.w), np.asarray(one.state.w), **TOL)
    assert not np.allclose(np.asarray(dp.state.w[0]), toy.init_fn(jax.random.PRNGKey(0)).w)  # it trained
    for a, b in zip(one.history, dp.history, strict=True):
        assert a["step"] == b["step"]
        np.testing.assert_allclose(b["loss"], a["loss"], rtol=1e-4)
    assert dp.history[-1]["loss"] < dp.history[0]["loss"] / 2


def test_data_parallel_is_compiled_as_split_batch_plus_gradient_all_reduce():
    m = mesh(1, 4)
    with_hook = compiled_text(STEPS["dp16"], m, runs=1)
    without = compiled_text(make_step(16, hook=False), m, runs=1)
    # each device gathers its quarter of the batch (4 of 16 rows of x) and the gradient is summed
    assert "all-reduce" in with_hook
    assert has_x_batch(with_hook, 4) and not has_x_batch(with_hook, 16)
    # without the hook nothing says how to split the batch: every device computes all of it
    assert "all-reduce" not in without and has_x_batch(without, 16)


def test_seed_sweep_sharded_over_4_devices_equals_one_device():
    one = reference("toy", (0, 1, 2, 3))
    swept = train(toy.init_fn, toy.step_fn, DATA, CFG, seeds=[0, 1, 2, 3], mesh=mesh(4, 1))
    # runs are independent: nothing is reduced across devices, so the match is exact
    np.testing.assert_array_equal(np.asarray(swept.state.w), np.asarray(one.state.w))
    w = swept.state.w
    assert w.sharding.spec == P("seeds")
    assert shard_rows(w) == {d.id: (i, i + 1) for i, d in enumerate(jax.devices())}
    assert swept.state.step.sharding.spec == P("seeds")  # every leaf of the state, not just params
    assert {r["run"] for r in swept.history} == {0, 1, 2, 3}


def test_hparam_sweep_sharded():
    ref = reference("toy", (0, 1, 2, 3))  # toy's default lr is 0.05
    hp = {"lr": jnp.asarray([0.0, 0.05, 0.05, 0.05])}
    swept = train(toy.init_with_hparams, toy.step_fn, DATA, CFG, seeds=[0, 1, 2, 3], hparams=hp, mesh=mesh(4, 1))
    np.testing.assert_array_equal(np.asarray(swept.state.w[1:]), np.asarray(ref.state.w[1:]))
    w0 = toy.init_fn(jax.random.fold_in(jax.random.PRNGKey(0), 0)).w
    np.testing.assert_array_equal(np.asarray(swept.state.w[0]), np.asarray(w0))  # lr 0: unchanged
    np.testing.assert_array_equal(np.asarray(swept.state.lr), np.asarray(hp["lr"]))
    assert swept.state.lr.sharding.spec == P("seeds")


def test_seeds_and_data_2x2_compiles_once():
    one = reference("dp16", (0, 1))
    seen = []

    def eval_fn(state, step):
        seen.append(state.w.sharding.spec)
        return {"w0": state.w[:, 0]}

    TRACES["dp"] = 0
    both = train(toy.init_fn, STEPS["dp16"], DATA, CFG, seeds=[0, 1], mesh=mesh(2, 2), eval_fn=eval_fn)
    assert TRACES["dp"] == 1  # one trace for all 4 chunks
    assert seen == [P("seeds")]  # eval_fn gets the sharded state
    np.testing.assert_allclose(np.asarray(both.state.w), np.asarray(one.state.w), **TOL)
    rows = shard_rows(both.state.w)  # 2 runs x 2 batch halves: each run lives on 2 devices
    assert sorted(rows.values()) == [(0, 1), (0, 1), (1, 2), (1, 2)]
    text = compiled_text(STEPS["dp16"], mesh(2, 2), runs=2)
    assert "all-reduce" in text and has_x_batch(text, 8)  # one run, half its batch per device


def test_default_layout_for_runs():
    assert dict(sharding.make_mesh(None, runs=4).shape) == {"seeds": 4, "data": 1}
    assert dict(sharding.make_mesh(None, runs=2).shape) == {"seeds": 2, "data": 2}
    assert dict(sharding.make_mesh(None).shape) == {"seeds": 1, "data": 4}
    assert dict(sharding.make_mesh(2, runs=6).shape) == {"seeds": 2, "data": 1}
    assert sharding.mesh_from_flags(None, runs=3).size == 4
    with pytest.raises(ConfigError, match="divisible by 4"):
        train(toy.init_fn, toy.step_fn, DATA, CFG, seeds=[0, 1, 2], mesh=mesh(4, 1))


def test_resume_on_another_mesh(tmp_path):
    full = reference("dp16", (0, 1))
    run_dir = str(tmp_path / "run")
    half = TrainConfig(num_steps=50, log_every=25, progress=False)
    train(toy.init_fn, STEPS["dp16"], DATA, half, seeds=[0, 1], run_dir=run_dir)  # first half: one device
    second = train(toy.init_fn, STEPS["dp16"], DATA, CFG, seeds=[0, 1], run_dir=run_dir, mesh=mesh(2, 2))
    assert second.resumed_from == 50
    assert second.state.w.sharding.spec == P("seeds")  # restored straight onto the mesh
    np.testing.assert_allclose(np.asarray(second.state.w), np.asarray(full.state.w), **TOL)


def test_given_state_is_placed_on_mesh():
    start = reference("toy", (0, 1, 2, 3)).state

    def copy():  # train donates the state it is given
        return jax.tree.map(jnp.copy, start)

    on_one = train(toy.init_fn, toy.step_fn, DATA, CFG, seeds=[0, 1, 2, 3], state=copy())
    on_mesh = train(toy.init_fn, toy.step_fn, DATA, CFG, seeds=[0, 1, 2, 3], state=copy(), mesh=mesh(4, 1))
    assert on_mesh.state.w.sharding.spec == P("seeds")
    np.testing.assert_array_equal(np.asarray(on_mesh.state.w), np.asarray(on_one.state.w))


# --------------------------------------------------------------------- the real learners

REAL_CFG = TrainConfig(num_steps=4, log_every=2, progress=False)
REAL_TOL = dict(rtol=2e-4, atol=2e-5)  # Adam divides by sqrt(v): reduction-order noise grows a bit


def assert_trees_close(a, b, **tol):
    """Leaf by leaf within `tol`, and finite: assert_allclose counts NaN == NaN, and this file
    runs at --xla_backend_optimization_level=0, where a 0/0 in jnp.min's gradient once gave NaN
    that the default level and op-by-op execution did not (docs/notes/sharding.md)."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
        np.testing.assert_allclose(x, y, **tol)


def same_program(step_a, step_b, init_fn, data):
    """Both step functions trace to the same jaxpr on one device (nothing is compiled or run)."""
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(init_fn, key)
    return str(jax.make_jaxpr(step_a)(state, data, key)) == str(jax.make_jaxpr(step_b)(state, data, key))


def calls_shard_batch(step_fn, init_fn, data, m):
    """Traced under mesh `m`, the step constrains its batch to the 'data' axis. (Equal numbers
    alone would not show it: a replicated batch gives them too, just without the speed-up.)"""
    state = jax.eval_shape(init_fn, jax.random.PRNGKey(0))
    with jax.set_mesh(m):
        jaxpr = str(jax.make_jaxpr(step_fn)(state, data, jax.random.PRNGKey(0)))
    return "spec=P('data',)" in jaxpr


def stacked_init(init_fn, runs):
    return jax.jit(jax.vmap(init_fn))(jax.random.split(jax.random.PRNGKey(0), runs))


def compare_on_mesh(init_fn, step_fn, data, runs, m):
    """The same training from the same stacked state on one device and on mesh `m`."""
    state = stacked_init(init_fn, runs)
    seeds = list(range(runs))
    one = train(init_fn, step_fn, data, REAL_CFG, seeds=seeds, state=jax.tree.map(jnp.copy, state))
    dp = train(init_fn, step_fn, data, REAL_CFG, seeds=seeds, state=state, mesh=m)
    return one, dp


@pytest.mark.parametrize("learner, runs, layout", [("opal", 2, (2, 2)), ("cql", 1, (1, 4))])
def test_real_update_data_parallel_equals_one_device(learner, runs, layout):
    """OPAL pretraining and CQL, their batch through shard_batch, on 4 devices == on one."""
    agent = pytest.importorskip(f"opal_jax.agents.{learner}")
    cfg, init_fn, step_fn, data = sharding.synthetic_job(learner, batch_size=8, hidden=8, gru_layers=1,
                                                         num_cql_actions=2)
    # the job steps with the learner's own make_step_fn, which calls shard_batch (identity here: no mesh)
    assert same_program(step_fn, agent.make_step_fn(cfg), init_fn, data)
    assert calls_shard_batch(step_fn, init_fn, data, mesh(*layout))
    one, dp = compare_on_mesh(init_fn, step_fn, data, runs, mesh(*layout))
    assert_trees_close(dp.state, one.state, **REAL_TOL)
    for a, b in zip(one.history, dp.history, strict=True):
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-3, atol=1e-5, err_msg=k)
    leaf = jax.tree.leaves(dp.state)[0]
    assert leaf.sharding.spec == P("seeds")
    if runs > 1:
        assert not np.allclose(np.asarray(leaf[0]), np.asarray(leaf[1]))  # the runs really differ
