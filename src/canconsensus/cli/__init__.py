"""The command line: one module per subcommand, each with ``add_subparser()``."""

from __future__ import annotations

import sys

__all__ = ["entry"]


def entry() -> int:
    """The ``canconsensus`` command (and ``python -m canconsensus``): :func:`~canconsensus.
    cli.main.main`, with a Ctrl-C during its imports (most of a second, before main() can
    catch one) one line and status 130 as well, not a traceback."""
    try:
        from canconsensus.cli.main import main
    except KeyboardInterrupt:
        print("canconsensus: interrupted", file=sys.stderr)
        return 130
    return main()
