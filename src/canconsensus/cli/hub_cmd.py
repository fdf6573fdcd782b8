"""``canconsensus hub``: the loopback hub, for node processes started by hand."""

from __future__ import annotations

import argparse
import signal
import sys

from canconsensus.errors import CanConsensusError
from canconsensus.plugins.hub import LOOPBACK_HOSTS
from canconsensus.plugins.hub_server import CannotListenError, open_hub, serve_until_signalled


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "hub", help="run the loopback hub that node processes meet on without SocketCAN",
        description="Run the loopback hub until Ctrl-C: every python-can bus opened with "
        "-i hub -c HOST:PORT/NAME joins bus NAME on it (frames go to every other bus "
        "of that name, as on python-can's virtual bus, but across processes).")
    p.add_argument("--host", default=LOOPBACK_HOSTS[0], choices=LOOPBACK_HOSTS,
                   help="loopback address to listen on (default %(default)s)")
    p.add_argument("--port", type=int, default=0,
                   help="port to listen on (default: a free one, printed)")
    p.add_argument("--timed", action="append", default=[], metavar="NAME=BITRATE[/DATA]",
                   help="make bus NAME a timed segment on the wall clock at BITRATE "
                   "(arbitration, wire time; CAN FD with /DATA_BITRATE); repeatable")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        hub = open_hub(args.host, args.port, args.timed)
    except (CannotListenError, ValueError) as exc:
        raise CanConsensusError(str(exc)) from None
    where = hub.where
    print(f"hub listening on {where}; nodes join with -i hub -c {where}/canconsensus",
          file=sys.stderr, flush=True)
    if serve_until_signalled(hub) == signal.SIGINT:
        raise KeyboardInterrupt  # Ctrl-C: the command's one line, exit 130
    return 0  # SIGTERM: asked to stop, stopped cleanly
