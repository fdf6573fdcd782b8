"""``canconsensus keys SCENARIO -o FILE``: a SecOC key file, one AES-128 key per sender."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from canconsensus.cli.common import (
    add_scenario_argument,
    add_scenario_overrides,
    scenario_from_args,
)
from canconsensus.consensus.roles import sending_nodes
from canconsensus.errors import CanConsensusError
from canconsensus.network.keys import generate_keys, write_key_file


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("keys", help="write a SecOC key file for a scenario's nodes")
    add_scenario_argument(p)
    add_scenario_overrides(p)
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="key file to write (mode 0600; never printed)")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    out: Path = args.output
    if out.is_file() and not args.force:
        raise CanConsensusError(f"-o {out}: exists; give --force to replace its keys")
    nodes = sending_nodes(scenario.graph.n_agents)
    try:
        write_key_file(out, generate_keys(nodes), overwrite=args.force)
    except OSError as exc:
        raise CanConsensusError(f"-o {out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {out}: keys of {', '.join(nodes)}", file=sys.stderr)
    return 0
