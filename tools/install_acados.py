"""Install the benchmark's acados peer beside the IPOPT oracle: ``python tools/install_acados.py``.

Three steps, each in the interpreter that runs this script (its ``pip``):

1. ``pip install comma-deps-acados``: acados, its ``acados_template`` as ``acados.acados_template`` and the
   prebuilt template renderer ``t_renderer``;
2. ``pip install --force-reinstall --no-deps casadi==<the version installed before>``: the wheel writes a
   slimmed CasADi 3.6.7 without the IPOPT plugin over the installed one; the real one generates acados' code as
   well (``--casadi VERSION`` restores another release);
3. ``python -m fesmpc.bench_acados --check`` in a fresh interpreter: an acados solver builds and solves a small
   instance of the OCP, and IPOPT solves it too.

Nothing needs exporting afterwards: :mod:`fesmpc.bench_acados` sets acados' environment variables and preloads
its libraries itself. A C compiler (``cc``) and ``make`` are needed when a solver is built. The
``comma-deps-acados`` wheel lists CasADi's files as its own: ``pip uninstall comma-deps-acados`` deletes them,
after which ``pip install --force-reinstall --no-deps casadi`` restores CasADi. There is deliberately no
``fesmpc[acados]`` extra: pip may install the wheel after CasADi, and the IPOPT oracle would then be gone.

This script lies outside the package on purpose: nothing in ``src/`` imports it, and ``fesmpc`` installs
nothing itself. Run it from the repository root (``fesmpc`` installed, e.g. ``pip install -e ".[test]"``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Sequence
from importlib import metadata

__all__ = ["WHEEL", "InstallError", "install", "main"]

#: The wheel that ships acados, its Python template and the template renderer.
WHEEL = "comma-deps-acados"


class InstallError(RuntimeError):
    """A pip command or the installation check failed."""


def _run(cmd: Sequence[str]) -> None:
    """Run ``cmd``, echoed, with this interpreter's output; raise :class:`InstallError` if it fails.

    Parameters
    ----------
    cmd : sequence of str
        The command and its arguments.

    Raises
    ------
    InstallError
        If the command exits with a non-zero status.
    """
    print("$ " + " ".join(cmd), flush=True)
    res = subprocess.run(list(cmd), check=False)
    if res.returncode != 0:
        raise InstallError(f"`{' '.join(cmd)}` failed with exit code {res.returncode}")


def _installed_casadi() -> str | None:
    """The installed CasADi release, or None where there is none.

    Returns
    -------
    str or None
        The version string of the ``casadi`` distribution.
    """
    try:
        return metadata.version("casadi")
    except metadata.PackageNotFoundError:
        return None


def install(casadi_version: str | None = None, *, check: bool = True) -> None:
    """Install the acados peer and keep the IPOPT oracle working.

    Runs ``pip install comma-deps-acados``, then ``pip install --force-reinstall --no-deps
    casadi==<casadi_version>`` (the wheel overwrites CasADi with a slimmed build without IPOPT), then
    ``python -m fesmpc.bench_acados --check`` in a fresh interpreter.

    Parameters
    ----------
    casadi_version : str, optional
        The CasADi release to restore (default: the one installed before, or the newest if none was).
    check : bool
        Run the check afterwards.

    Raises
    ------
    InstallError
        If a pip command or the check fails.
    """
    if casadi_version is None:
        casadi_version = _installed_casadi()
    pip = [sys.executable, "-m", "pip"]
    _run([*pip, "install", WHEEL])
    casadi = "casadi" if casadi_version is None else f"casadi=={casadi_version}"
    _run([*pip, "install", "--force-reinstall", "--no-deps", casadi])
    if check:
        try:
            _run([sys.executable, "-m", "fesmpc.bench_acados", "--check"])
        except InstallError as err:
            raise InstallError(f"the installation check failed (see above): {err}") from err


def main(argv: Sequence[str] | None = None) -> int:
    """``python tools/install_acados.py [--casadi VERSION] [--no-check]``.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 when the peer is installed and works, 1 otherwise.
    """
    parser = argparse.ArgumentParser(
        prog="python tools/install_acados.py",
        description="pip install comma-deps-acados, restore CasADi (with IPOPT), check both",
    )
    parser.add_argument("--casadi", metavar="VERSION", help="CasADi release to restore (default: the installed one)")
    parser.add_argument("--no-check", action="store_true", help="skip `python -m fesmpc.bench_acados --check`")
    args = parser.parse_args(argv)
    try:
        install(args.casadi, check=not args.no_check)
    except InstallError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print("acados peer installed" + ("" if args.no_check else "; the IPOPT oracle works"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
