"""`opal_jax/cli.py`: the argparse commands built from config dataclasses document every flag."""

import dataclasses
import importlib

import pytest

from opal_jax.cli import field_docs


@pytest.mark.parametrize("config", ["experiments.offline:OfflineConfig", "opal_jax.envs.expert:ExpertConfig"])
def test_every_flag_of_the_argparse_commands_has_a_docstring(config):
    module, name = config.split(":")
    cls = getattr(importlib.import_module(module), name)
    assert set(field_docs(cls)) == {f.name for f in dataclasses.fields(cls)}


@pytest.mark.parametrize("argv, expected", [
    (["pretrain", "--dataset", "{tmp}/nope.hdf5"], "pretrain: DatasetError: {tmp}/nope.hdf5: no such file"),
    (["primitives", "check", "--primitives", "{tmp}", "--dataset", "{tmp}/nope.hdf5", "--env", "pointmaze-umaze"],
     "primitives check: CheckpointError: {tmp} is not a saved Primitives directory"),
    (["primitives", "check", "--primitives", "{tmp}", "--dataset", "{tmp}/nope.hdf5", "--env", "pointmaze-umaze",
      "--oracle-noise", "0.3"], "primitives check: ConfigError: --oracle-noise 0.3 noises the oracle's z: give --oracle-episodes"),
    (["primitives", "check", "--primitives", "{tmp}", "--env", "pointmaze-umaze"],
     "primitives check: ConfigError: --num-windows 1024 replays the data: give --dataset FILE"),
    (["primitives", "check", "--primitives", "{tmp}", "--env", "pointmaze-umaze", "--num-windows", "0",
      "--replay-episodes", "2"], "primitives check: ConfigError: --replay-episodes replays the data: give --dataset FILE"),
    (["primitives", "check", "--primitives", "{tmp}", "--env", "pointmaze-umaze", "--num-windows", "0"],
     "primitives check: ConfigError: --num-windows 0 and no --prior-episodes"),
])
def test_bad_input_is_one_line_on_stderr_and_exit_code_2(tmp_path, capsys, argv, expected):
    from opal_jax.cli import main

    tmp = str(tmp_path)
    assert main([a.format(tmp=tmp) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(expected.format(tmp=tmp)) and "Traceback" not in err
