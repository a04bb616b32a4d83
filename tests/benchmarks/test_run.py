"""The benchmark harness: kernel counting from HLO, ratios, CLI parsing, and one tiny real run."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from benchmarks import run


def _nested(outer: int, inner: int):
    def f(x):
        def inner_step(c, _):
            return jnp.tanh(c @ c) + 1.0, None

        def outer_step(c, _):
            return jax.lax.scan(inner_step, c, None, length=inner)[0] * 2.0, None

        return jax.lax.scan(outer_step, x, None, length=outer)[0]

    return jax.jit(f).lower(jnp.ones((4, 4))).compile().as_text()


def test_count_kernels_multiplies_nested_trip_counts():
    one = run.count_kernels(_nested(3, 4), updates=3)
    two = run.count_kernels(_nested(3, 8), updates=3)
    assert one["while_loops"] == 2
    # Doubling the inner trip count adds exactly 4 more inner iterations' kernels per update.
    per_inner_iter = (two["kernels_per_update"] - one["kernels_per_update"]) / 4
    assert per_inner_iter >= 2  # at least the matmul and the tanh/add fusion
    assert one["kernels_per_update"] > 4 * per_inner_iter - 1e-9
    assert run.count_kernels(_nested(3, 4), updates=7)["kernels_per_update"] is None  # no such loop


def test_ratios_use_torch_then_flax_reference():
    ctx = run.Context(run.BenchConfig(quick=True), "cmd", "date", "dev")
    ctx.row("opal_jax_reference_gru", 50, 10.0)
    ctx.row("opal_jax", 50, 30.0)
    ctx.row("opal_jax_seeds", 50, 20.0, seeds=4)
    ctx.row("opal_jax", 4096, 5.0)
    run.add_ratios(ctx.rows)
    by = {(r["what"], r["batch"]): r for r in ctx.rows}
    assert by[("opal_jax", 50)]["ratio_vs_reference"] == 3.0
    assert by[("opal_jax_seeds", 50)]["ratio_vs_reference"] == 8.0  # windows/s: 20 * 50 * 4 vs 10 * 50
    assert by[("opal_jax", 4096)]["ratio_vs_reference"] is None
    ctx.row("torch_reference", 50, 15.0)
    run.add_ratios(ctx.rows)
    assert by[("opal_jax", 50)]["ratio_vs_reference"] == 2.0
    assert by[("opal_jax", 50)]["reference"].startswith("torch_reference")


def test_parse_args_rejects_unknown_names():
    assert run.parse_args(["--only", "gru,opal", "--quick"]).only == ("gru", "opal")
    with pytest.raises(SystemExit):
        run.parse_args(["--only", "nonsense"])
    with pytest.raises(SystemExit):
        run.parse_args(["--batches", "0"])


@pytest.mark.slow
def test_quick_gru_run_writes_rows(tmp_path):
    out = tmp_path / "bench.json"
    assert run.main(["--quick", "--only", "gru", "--batches", "4", "--reps", "1", "--hidden", "8", "--gru-layers", "1",
                     "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["what"] for r in rows] == ["bigru_reference", "bigru_fast_rolled", "bigru_fast_autodiff",
                                           "bigru_fast_recompute", "bigru_fast"]
    for r in rows:
        assert r["updates_per_s"] > 0 and r["windows_per_s"] == pytest.approx(4 * r["updates_per_s"])
        assert {"device", "batch", "command", "date", "ratio_vs_reference"} <= set(r)
        assert r["kernels_per_update"] > 0
    # Unrolled straight-line code has no time loop left: fewer launches than the rolled loop.
    assert rows[-1]["kernels_per_update"] < rows[1]["kernels_per_update"]
    assert rows[-1]["ratio_vs_reference"] is not None
