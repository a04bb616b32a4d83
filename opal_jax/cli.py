"""`python -m opal_jax <command> [args]`: a thin dispatcher. Each command lives in the module
that owns its concern and exposes `main(argv) -> int`; imports are lazy so `--help` is fast and
commands that need no MuJoCo never import it."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import sys
from collections.abc import Callable
from typing import Any

from opal_jax.errors import OpalError

COMMANDS: dict[str, tuple[str, str]] = {
    # command: (module, help)
    "data info": ("opal_jax.data.info", "summarise a dataset file (D4RL HDF5, Minari, OGBench/plain npz)"),
    "data generate": ("opal_jax.envs.datagen", "collect a D4RL-style diverse dataset in MJX"),
    "expert": ("opal_jax.envs.expert", "train the ant goal-reaching controller (GPU)"),
    "pretrain": ("opal_jax.train.pretrain", "learn OPAL primitives (encoder, primitive policy, prior)"),
    "primitives check": ("opal_jax.envs.fidelity", "closed-loop fidelity of saved primitives on held-out windows"),
    "offline": ("experiments.offline", "offline RL: cql_opal | cql | iql | bc | cql_opal_c1"),
    "table": ("experiments.table", "collect results/*/*.json into the paper's table"),
    "curves": ("experiments.curves", "several results files' success curves on one plot"),
    "imitation": ("experiments.imitation", "few-shot imitation: BC+OPAL vs BC"),
    "online": ("experiments.online", "online RL on primitives: SAC+OPAL vs SAC"),
    "demo": ("experiments.demo", "the full CPU pipeline on the built-in default"),
    "bench": ("benchmarks.run", "speed benchmarks (docs/BENCHMARKS.md)"),
}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass, whitespace-collapsed: the `--help` text of
    the argparse commands whose flags are a config dataclass's fields (tyro reads them itself)."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for field, doc in zip(body[:-1], body[1:], strict=True):
        if (isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
                and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant)):
            docs[field.target.id] = " ".join(str(doc.value.value).split())
    return docs


def flag_help(doc: str, default) -> str:
    """argparse help for one field: its doc (a literal % escaped) + the default, unless the doc
    names its own; a None default is 'the env/method preset', a tuple prints comma-separated."""
    doc = doc.replace("%", "%%")
    if "default" in doc:
        return doc
    if default is None:
        default = "the env/method preset"
    elif isinstance(default, tuple):
        default = ",".join(map(str, default))
    return f"{doc} (default: {default})".lstrip()


def parse_bool(s: str) -> bool:
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


def int_tuple(s: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in str(s).replace(" ", "").split(",") if x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def add_dataclass_flags(parser: argparse.ArgumentParser, cls: type, switches: tuple[str, ...] = (),
                        types: dict[str, Callable[[str], Any]] | None = None) -> None:
    """One `--field-name` flag per field of the dataclass `cls`, typed by its annotation (tuples
    comma-separated, bools as values true/false) unless `types` names a parser for it, helped by
    its docstring and default; fields in `switches` become `--x / --no-x`."""
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        flag, help_ = "--" + f.name.replace("_", "-"), flag_help(docs.get(f.name, ""), f.default)
        if f.name in switches:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_)
            continue
        t = str(f.type)
        typ = (types or {}).get(f.name) or (int_tuple if "tuple" in t else parse_bool if "bool" in t
                                            else int if "int" in t else float if "float" in t else str)
        parser.add_argument(flag, type=typ, default=f.default, help=help_)


def _usage() -> str:
    lines = ["usage: python -m opal_jax <command> [args]", "", "commands:"]
    lines += [f"  {name:<17} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    for n_words in (2, 1):
        name = " ".join(argv[:n_words])
        if name in COMMANDS:
            module = importlib.import_module(COMMANDS[name][0])
            try:
                return int(module.main(argv[n_words:]) or 0)
            except OpalError as e:  # bad input (data, config, checkpoint): one line, not a traceback
                print(f"{name}: {type(e).__name__}: {e}", file=sys.stderr)
                return 2
    print(f"unknown command: {' '.join(argv[:2])}\n\n{_usage()}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
