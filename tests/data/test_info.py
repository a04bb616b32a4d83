import json
import os
import subprocess
import sys

import numpy as np

from opal_jax import cli
from opal_jax.data import Dataset, summarize
from opal_jax.data.info import length_histogram
from tests.data.layouts import episode_arrays, sha256, write_d4rl_file

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_summarize_known_numbers():
    a = episode_arrays([6, 9, 5], [False, True, False])
    a["rewards"][:] = 0
    a["rewards"][[3, 14]] = 1.0
    s = summarize(Dataset.from_arrays(**a), c=5)
    assert s["transitions"] == 20 and s["episodes"] == 3
    assert s["terminals"] == 1 and s["timeouts"] == 2
    assert s["episode_length"] == {"min": 5, "max": 9, "mean": 20 / 3, "median": 6.0}
    assert s["windows"] == 2 + 5 + 1
    assert s["windows_with_terminal_tail"] == 2 + 9 + 1
    assert s["rewards"]["nonzero"] == 2 and s["rewards"]["sum"] == 2.0
    assert s["obs_dim"] == 3 and s["action_dim"] == 2
    assert sum(n for _, _, n in s["episode_length_histogram"]) == 3
    s = summarize(Dataset.from_arrays(**a), c=50)
    assert s["windows"] == 0 and s["windows_with_terminal_tail"] == 9


def test_length_histogram_bins():
    assert length_histogram(np.array([7, 7, 7])) == [(7, 7, 3)]
    h = length_histogram(np.array([1, 2, 2, 10]), bins=3)
    assert [n for *_, n in h] == [3, 0, 1] and h[0][0] == 1 and h[-1][1] == 10


def test_cli_data_info_text(tmp_path, capsys):
    a = episode_arrays([6, 9, 5], [False, True, False])
    path = write_d4rl_file(str(tmp_path / "d.hdf5"), a, infos={"goal": np.zeros((20, 2))})
    before = sha256(path)
    assert cli.main(["data", "info", path, "--c", "5"]) == 0
    out = capsys.readouterr().out
    assert sha256(path) == before
    assert "transitions  20" in out and "episodes     3" in out
    assert "windows c=5  8 inside one episode, 12 with terminal tails allowed" in out
    assert "obs dim      3" in out and "action dim   2" in out and "goal (2,)" in out
    assert out.count("|") >= 2  # histogram bars


def test_cli_json_and_errors(tmp_path, capsys):
    a = episode_arrays([6, 9, 5], [False, True, False])
    path = write_d4rl_file(str(tmp_path / "d.hdf5"), a)
    assert cli.main(["data", "info", path, "--c", "3", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["windows"] == 4 + 7 + 3 and s["c"] == 3
    assert cli.main(["data", "info", str(tmp_path / "nope.hdf5")]) == 2  # as every command's bad input
    err = capsys.readouterr().err
    assert err.startswith("data info: DatasetError: ") and "no such file" in err and len(err.splitlines()) == 1


def test_python_m_opal_jax_data_info(tmp_path):
    a = episode_arrays([30, 20], [True, False])
    a["terminals"][:] = False
    path = write_d4rl_file(str(tmp_path / "old.hdf5"), a, drop=("timeouts",))
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false")
    res = subprocess.run([sys.executable, "-m", "opal_jax", "data", "info", path, "--c", "10",
                          "--max-episode-steps", "25"], capture_output=True, text=True, env=env,
                         timeout=120, cwd=str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert "warning:" in res.stderr and "max_episode_steps=25" in res.stderr
    assert "episodes     2" in res.stdout and "windows c=10  32 inside one episode" in res.stdout
