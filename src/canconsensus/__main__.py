"""``python -m canconsensus``."""

from canconsensus.cli import entry

raise SystemExit(entry())
