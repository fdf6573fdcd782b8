"""The command line: one module per subcommand, each with ``add_subparser()``."""

from __future__ import annotations

import gc
import sys

__all__ = ["entry"]


def entry() -> int:
    """The ``canconsensus`` command (and ``python -m canconsensus``): :func:`~canconsensus.
    cli.main.main`, with a Ctrl-C during its imports (most of a second, before main() can
    catch one) one line and status 130 as well, not a traceback. The interpreter is to
    exit when it returns: it leaves the collector frozen."""
    try:
        from canconsensus.cli.main import main
    except KeyboardInterrupt:
        print("canconsensus: interrupted", file=sys.stderr)
        return 130
    code = main()
    # The command is done; what stays is some 700 modules (numpy, scipy, python-can,
    # cantools) and their objects, which the interpreter tears down at exit. Its
    # collector's passes over them took 0.1 s of every command, 2 to 3% of a run. What
    # is garbage now is collected now, as at exit (finalizers run, files flush); the
    # objects still in use are then frozen out of the collector, and freed at exit by
    # their reference counts alone.
    gc.collect()
    gc.freeze()
    return code
