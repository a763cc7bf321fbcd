"""``python -m fesmpc``: the command line (the same as the ``fesmpc`` command)."""

from .cli import main

raise SystemExit(main())
