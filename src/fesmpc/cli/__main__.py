"""``python -m fesmpc.cli``: the ``fesmpc`` command."""

from . import main

raise SystemExit(main())
