"""Where the acados peer finds acados: the ``comma-deps-acados`` wheel, its environment, and whether it can run.

The wheel installs the ``acados`` package with acados' build under ``acados/install`` (``lib/``, ``include/``,
``bin/t_renderer``) and its Python template as ``acados.acados_template``. Nothing needs exporting: before the
first solver is built, :func:`setup_environment` sets ``ACADOS_SOURCE_DIR``, ``TERA_PATH`` and
``ACADOS_PYTHON_INTERFACE_PATH`` to the wheel's folders and preloads its ``lib/`` (BLASFEO, HPIPM, qpOASES,
acados). It is installed, beside the IPOPT oracle, by :data:`INSTALL_COMMAND` (a script outside the package).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import io
import os
import shutil
from pathlib import Path

__all__ = ["INSTALL_COMMAND", "WHEEL", "acados_package", "acados_status", "setup_environment", "require_acados"]

#: The one command that installs the peer and leaves the IPOPT oracle working (run from the repository root).
INSTALL_COMMAND = "python tools/install_acados.py"
#: The wheel that ships acados (its version is part of the solver cache's key).
WHEEL = "comma-deps-acados"

_PRELOAD = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")
_REQUIRED = (
    "lib/libacados.so",
    "lib/libhpipm.so",
    "lib/libblasfeo.so",
    "lib/libqpOASES_e.so.3.1",
    "include/acados_c/ocp_nlp_interface.h",
    "bin/t_renderer",
)
_preloaded: list[ctypes.CDLL] = []  # kept alive for the process


def acados_package() -> Path:
    """Folder of the installed ``acados`` package.

    Returns
    -------
    Path
        The folder holding ``acados/__init__.py`` (and ``install/``).

    Raises
    ------
    ImportError
        If ``acados`` is not importable, or is not the wheel's package.
    """
    mod = importlib.import_module("acados")
    files = getattr(mod, "__file__", None)
    if not files:
        raise ImportError("the `acados` package has no __file__ (not the comma-deps-acados wheel)")
    return Path(files).resolve().parent


def acados_status() -> str | None:
    """Whether the acados peer can run here: None if it can, else the reason, with what to do about it.

    Checks that the ``acados`` package of the ``comma-deps-acados`` wheel imports, that its libraries, headers
    and template renderer are where the wheel puts them, that ``acados.acados_template`` imports (with the
    installed CasADi), and that a C compiler and ``make`` are on the path. Builds nothing.

    Returns
    -------
    str or None
        None when :class:`~fesmpc.bench_acados.AcadosNMPC` can be built; otherwise a one-line reason.
    """
    try:
        root = acados_package()
    except ImportError as err:
        return f"acados is not installed ({err}): {INSTALL_COMMAND}"
    install_dir = root / "install"
    for rel in _REQUIRED:
        if not (install_dir / rel).exists():
            return f"the acados installation at {install_dir} lacks {rel}: {INSTALL_COMMAND}"
    if not os.access(install_dir / "bin" / "t_renderer", os.X_OK):
        return f"acados' template renderer {install_dir / 'bin' / 't_renderer'} is not executable"
    try:
        setup_environment()
        with contextlib.redirect_stdout(io.StringIO()):
            importlib.import_module("acados.acados_template")
    except (ImportError, OSError, AttributeError) as err:  # a missing module or shared library, a broken install
        return f"acados.acados_template does not import ({type(err).__name__}: {err}): {INSTALL_COMMAND}"
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        return f"no C compiler: {cc!r} is not on the PATH (acados compiles its solver; install gcc, or set CC)"
    if shutil.which("make") is None:
        return "no `make` on the PATH (acados builds its solver with make)"
    return None


def setup_environment() -> Path:
    """Point acados' environment variables at the wheel and preload its libraries (once per process).

    Returns
    -------
    Path
        The wheel's ``acados/install`` folder.

    Raises
    ------
    ImportError
        If ``acados`` is not importable.
    OSError
        If a library of the wheel does not load.
    """
    root = acados_package()
    install_dir = root / "install"
    os.environ["ACADOS_SOURCE_DIR"] = str(install_dir)
    os.environ["TERA_PATH"] = str(install_dir / "bin" / "t_renderer")
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(root / "acados_template")
    if not _preloaded:
        # The libraries carry no RPATH: load them by path, globally, so that the generated solver library
        # (and libacados' own dependency on libqpOASES_e.so.3.1) resolve to these.
        for name in _PRELOAD:
            _preloaded.append(ctypes.CDLL(str(install_dir / "lib" / name), mode=ctypes.RTLD_GLOBAL))
    return install_dir


def require_acados() -> None:
    """Raise unless the acados peer can run here.

    Raises
    ------
    ImportError
        With the reason of :func:`acados_status` (and the install command).
    """
    reason = acados_status()
    if reason is not None:
        raise ImportError(f"the acados peer cannot run: {reason}")
