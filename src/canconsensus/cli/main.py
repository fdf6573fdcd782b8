"""Entry point: parses the subcommand and turns every known error into one line."""

from __future__ import annotations

import argparse
import logging
import os
import select
import sys
from collections.abc import Sequence
from typing import NoReturn

import can

from canconsensus import __version__
from canconsensus.cli import (
    dbc_cmd,
    design_cmd,
    hub_cmd,
    keys_cmd,
    node_cmd,
    replay_cmd,
    run_cmd,
    sweep_cmd,
)
from canconsensus.errors import CanConsensusError, first_line

LOG = logging.getLogger("canconsensus")

SUBCOMMANDS = (run_cmd, design_cmd, dbc_cmd, keys_cmd, node_cmd, hub_cmd, replay_cmd, sweep_cmd)


class _Version(argparse.Action):
    """``--version``: the version, and whether the hot path runs compiled (looked up only
    when asked: every other command starts without it)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> NoReturn:
        from canconsensus.compiled import describe

        print(f"{parser.prog} {__version__}, {describe()}")  # on stdout, as argparse's own
        parser.exit()


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit 2), not the usage.

    Subcommand parsers are of the same class (argparse makes them ``type(parent)``).
    """

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {text} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="canconsensus",
        description="Quantized leader-following consensus over CAN, co-simulated on python-can.",
    )
    parser.add_argument("--version", action=_Version)
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in SUBCOMMANDS:
        module.add_subparser(sub)
    return parser


def _stdout_closed() -> bool:
    """Whether the reader of our stdout has gone (a pipe's read end closed)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(event & select.POLLERR for _, event in poll.poll(0))
    except (OSError, ValueError, AttributeError):  # no file descriptor (a notebook's stdout)
        return False


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.verbose == 0:
        # python-can's and cantools' own warnings (a log line their reader skips, a retry
        # per connection attempt, a bus left open by a failed constructor, a DBC message
        # overwritten) would add lines to our one-line errors, which say what matters;
        # -v shows them.
        for name in ("can", "cantools"):
            logging.getLogger(name).setLevel(logging.ERROR)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("canconsensus: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not _stdout_closed():
            if args.debug:
                raise
            print(f"canconsensus {args.command}: error: broken pipe", file=sys.stderr)
            return 1
        # `canconsensus design paper | head`: the reader has what it wanted. Quiet, as
        # a tool killed by SIGPIPE; stdout to /dev/null so the flush at exit cannot fail.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # SIGPIPE
    except (CanConsensusError, can.CanError, OSError, argparse.ArgumentError) as exc:
        if args.debug:
            raise
        message = first_line(exc)
        print(f"canconsensus {args.command}: error: {message}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug of ours or of a library: still one line, still exit 1
        if args.debug:
            raise
        message = first_line(exc, "")
        print(f"canconsensus {args.command}: internal error: {type(exc).__name__}: {message} "
              "(a bug; --debug shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
