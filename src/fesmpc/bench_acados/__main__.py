"""``python -m fesmpc.bench_acados [--check]`` (:func:`fesmpc.bench_acados.cli.main`)."""

import sys

from .cli import main

__all__: list[str] = []

if __name__ == "__main__":
    sys.exit(main())
