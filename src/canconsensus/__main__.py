"""``python -m canconsensus``."""

from canconsensus.cli.main import main

raise SystemExit(main())
