"""`python -m opal_jax curves`: several results files' success curves on one plot."""

import json

import numpy as np
import pytest

from experiments import curves
from opal_jax import cli
from opal_jax.errors import ConfigError


def _write(path, curves_, tag="run"):
    path.write_text(json.dumps({"tag": tag, "final_success": [0.0], "curves": curves_}))
    return str(path)


def test_means_and_stds_over_seeds_each_on_its_own_steps(tmp_path):
    a = _write(tmp_path / "a.json", {"step": [50000, 100000], "success": [[0.2, 0.6], [0.4, 0.8]]}, "cql_opal")
    b = _write(tmp_path / "b.json", {"step": [50000, 100000, 150000], "success": [[0.0, 0.1, 0.5]]}, "cql")
    ca, cb = curves.load_curves([a, b])
    assert (ca.label, cb.label) == ("cql_opal", "cql")
    np.testing.assert_allclose(ca.mean, [0.3, 0.7])
    np.testing.assert_allclose(ca.std, [0.1, 0.1])  # population std, as final_success_std
    np.testing.assert_array_equal(cb.x, [50000, 100000, 150000])
    assert ca.x_unit == cb.x_unit == "updates"
    out = curves.plot([ca, cb], str(tmp_path / "plots" / "c.png"), "title")
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_online_files_use_environment_steps(tmp_path):
    # as experiments/online.py writes them: step = the seeds' mean env steps, x names the unit,
    # env_steps per seed
    a = _write(tmp_path / "a.json", {"step": [1e5, 2e5], "x": "env_steps", "env_steps": [[1e5, 2e5 - 8], [1e5, 2e5 + 8]],
                                     "loop_step": [10, 20], "success": [[0.1, 0.2], [0.3, 0.4]]})
    (c,) = curves.load_curves([a], ["SAC+OPAL"])
    assert c.x_unit == "env_steps" and c.label == "SAC+OPAL"
    np.testing.assert_array_equal(c.x, [1e5, 2e5])


def test_cli_prints_each_file_and_writes_the_plot(tmp_path, capsys):
    a = _write(tmp_path / "a.json", {"step": [1000, 2000], "success": [[0.5, 0.75], [0.25, 0.25]]}, "x")
    one = _write(tmp_path / "one.json", {"step": [2000], "success": [[0.5], [0.7]]}, "again")
    out = tmp_path / "p.png"
    assert cli.main(["curves", a, one, "--out", str(out), "--title", "t"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "x: 50.0 +- 25.0 % at 2000 updates (2 seeds)"
    assert lines[1] == "again: 60.0 +- 10.0 % at 2000 updates (2 seeds)"
    assert out.stat().st_size > 0


@pytest.mark.parametrize("content, message", [
    (None, "no such results file"),
    ("{not json", "not a JSON results file"),
    ({"tag": "t"}, "no 'curves' with 'success'"),
    ({"curves": {"step": [1, 2], "success": [[0.1, 0.2, 0.3]]}}, "expected (seeds, 2)"),
    ({"curves": {"step": [1, 2], "success": [[0.1, 0.2], [0.1]]}}, "differ in length"),
    ({"curves": {"step": [1, 2], "success": [[0.1, None]]}}, "not finite at seed row 0, point 1"),
    ({"curves": {"step": [2, 1], "success": [[0.1, 0.2]]}}, "must increase strictly"),
    ({"curves": {"step": [], "success": []}}, "non-empty"),
])
def test_bad_files_are_one_line_errors(tmp_path, content, message):
    p = tmp_path / "r.json"
    if isinstance(content, dict):
        p.write_text(json.dumps(content))
    elif content is not None:
        p.write_text(content)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        curves.load_curve(str(p))


def test_mixed_axes_labels_and_out_are_checked(tmp_path, capsys):
    off = _write(tmp_path / "off.json", {"step": [1, 2], "success": [[0.1, 0.2]]})
    on = _write(tmp_path / "on.json", {"step": [10, 20], "x": "env_steps", "env_steps": [[10, 20]], "success": [[0.1, 0.2]]})
    with pytest.raises(ConfigError, match="mix environment steps"):
        curves.load_curves([off, on])
    with pytest.raises(ConfigError, match="2 names for 1 files"):
        curves.load_curves([off], ["a", "b"])
    assert cli.main(["curves", off, "--out", str(tmp_path / "p.pdf")]) == 2
    assert "give a .png path" in capsys.readouterr().err
    assert not (tmp_path / "p.pdf").exists()


def test_legend_steps_are_short():
    from opal_jax.viz.curves import short_steps

    assert [short_steps(x) for x in (573000, 2553597, 246000, 999, 1e6)] == ["573k", "2.55M", "246k", "999", "1M"]
