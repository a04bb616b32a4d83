"""Results files are strict JSON: numpy values become numbers, NaN and infinities null."""

import json
import math

import numpy as np

from opal_jax.train.logging import json_ready, report_json, write_json


def _strict(token):
    raise AssertionError(f"non-JSON token {token}")


def test_json_ready_turns_numpy_into_plain_values_and_non_finite_floats_into_none():
    got = json_ready({"a": np.float32(0.5), "b": np.arange(3), "c": (1, np.int64(2)), "d": float("nan"),
                      "e": [np.inf, -math.inf, 1.5], "f": np.array([np.nan, 2.0]), "g": True, "h": None, 3: "k"})
    assert got == {"a": 0.5, "b": [0, 1, 2], "c": [1, 2], "d": None, "e": [None, None, 1.5],
                   "f": [None, 2.0], "g": True, "h": None, "3": "k"}
    assert type(got["b"][0]) is int and type(got["a"]) is float and got["g"] is True


def test_write_json_writes_strict_json_that_reads_back_as_json_ready_gives_it(tmp_path):
    path = str(tmp_path / "r.json")
    obj = {"rate": float("nan"), "curve": np.array([[0.25, np.inf]]), "n": np.int32(7)}
    write_json(path, obj)
    text = open(path).read()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text, parse_constant=_strict) == {"rate": None, "curve": [[0.25, None]], "n": 7}


def test_report_json_prints_and_writes_the_same_strict_json(tmp_path, capsys):
    path = str(tmp_path / "sub" / "report.json")
    report_json({"rate": np.float64("nan"), "seeds": np.arange(2), "ok": True}, path)
    printed = capsys.readouterr().out
    assert printed == open(path).read()
    assert json.loads(printed, parse_constant=_strict) == {"rate": None, "seeds": [0, 1], "ok": True}
