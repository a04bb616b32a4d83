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
