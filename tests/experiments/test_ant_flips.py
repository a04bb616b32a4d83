"""experiments/ant_flips.py: its settings parser and its summary (the MJX run itself is what
docs/notes/ant.md reports; compiling the ant on CPU is too slow for the suite)."""

import numpy as np
import pytest

from experiments.ant_flips import SETTINGS, main, parse_settings, summarize
from opal_jax.errors import ConfigError


def test_settings_round_trip_and_bad_input():
    assert parse_settings(";".join(f"{n},{h}" for n, h in SETTINGS)) == list(SETTINGS)
    assert parse_settings("1,0;") == [(1.0, 0.0)]
    for bad in ("1", "a,b", "0.1,1.5", "-1,0", "nan,0", "", ";"):
        with pytest.raises(ConfigError, match="--settings"):
            parse_settings(bad)


def test_summary_of_known_episodes():
    out = {"first_flip": np.array([-1, 100, 300, -1]), "end_flipped": np.array([False, True, True, False]),
           "reached": np.array([4.0, 1.0, 0.0, 3.0])}
    assert summarize(out) == {"ever_flipped": 0.5, "end_flipped": 0.5, "mean_first_flip_step": 200.0,
                              "targets_reached_per_episode": 2.0}
    none = summarize({"first_flip": np.array([-1, -1]), "end_flipped": np.zeros(2, bool), "reached": np.ones(2)})
    assert none["ever_flipped"] == 0.0 and none["mean_first_flip_step"] is None


def test_bad_contacts_and_sizes_are_refused_before_any_run(tmp_path):
    out = str(tmp_path / "f.json")
    with pytest.raises(ConfigError, match="--contacts"):  # the second set misspelt: nothing runs first
        main(["--contacts", "feet,alll", "--out", out])
    with pytest.raises(ConfigError, match="--integrators"):
        main(["--integrators", "Euler,rk4", "--out", out])
    with pytest.raises(ConfigError, match=">= 1"):
        main(["--episodes", "0", "--out", out])
    assert not (tmp_path / "f.json").exists()
