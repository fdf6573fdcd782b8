"""``canconsensus dbc SCENARIO -o FILE``: write the scenario's DBC."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from canconsensus.cli.common import (
    add_scenario_argument,
    add_scenario_overrides,
    scenario_from_args,
)
from canconsensus.errors import CanConsensusError
from canconsensus.files import replace_text
from canconsensus.network.dbc import dbc_text


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("dbc", help="write the DBC file of a scenario")
    add_scenario_argument(p)
    add_scenario_overrides(p)
    p.add_argument("-o", "--output", type=Path, help="DBC file to write (default: stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    text = dbc_text(scenario_from_args(args))
    if args.output is None:
        sys.stdout.write(text)
        return 0
    out: Path = args.output
    if out.is_dir() or not out.name:
        raise CanConsensusError(f"-o {out}: is a folder; give the DBC file to write")
    try:
        replace_text(out, text)
    except OSError as exc:
        raise CanConsensusError(f"-o {out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {out}", file=sys.stderr)  # stdout may be the file itself (-o /dev/stdout)
    return 0
