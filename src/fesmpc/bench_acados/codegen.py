"""The control step in C: templates shipped with the package (``c/``), rendered into the solver's folder.

Each control step of :class:`~fesmpc.bench_acados.AcadosNMPC` is one call into C: the initial-state bound,
the stage parameters whose reference changed, the shift of the previous iterate (inputs and states one stage
on, the last held) and the solve, in a function compiled into the acados solver library with acados'
custom-update mechanism, so the time per step is acados' and not that of a Python wrapper's setters.

The templates ``c/fesmpc_step.c`` and ``c/fesmpc_step.h`` are package data, read with
:mod:`importlib.resources`; their placeholders (:class:`string.Template`, ``${name}``) are the solver's name,
the horizon, the number of stage parameters and the line that reads the SQP iterations.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from string import Template

__all__ = ["SOURCE", "HEADER", "template", "templates_text", "render", "write_step_sources"]

#: File names of the control step's C source and header (templates in ``c/``, rendered beside acados' code).
SOURCE = "fesmpc_step.c"
HEADER = "fesmpc_step.h"

_PACKAGE = __name__.rpartition(".")[0]


def template(filename: str) -> str:
    """The text of the template ``c/<filename>`` shipped with the package.

    Parameters
    ----------
    filename : str
        :data:`SOURCE` or :data:`HEADER`.

    Returns
    -------
    str
        The template, placeholders unfilled.

    Raises
    ------
    FileNotFoundError
        If the package was installed without its C templates.
    """
    return resources.files(_PACKAGE).joinpath("c", filename).read_text(encoding="utf-8")


def templates_text() -> str:
    """Both templates, the source then the header, as one text (a part of the solver cache's key).

    Returns
    -------
    str
        ``template(SOURCE) + template(HEADER)``.
    """
    return template(SOURCE) + template(HEADER)


def render(name: str, horizon: int, n_params: int, mode: str) -> dict[str, str]:
    """The control step's C source and header for one solver.

    Parameters
    ----------
    name : str
        acados' model name (the prefix of the solver's C functions).
    horizon : int
        Stages N [-].
    n_params : int
        Stage parameters [-].
    mode : str
        The mode of :class:`~fesmpc.bench_acados.AcadosSettings`: in ``"rti"`` one SQP iteration per call, else
        the C step reads acados' ``sqp_iter``.

    Returns
    -------
    dict of str to str
        File name (:data:`SOURCE`, :data:`HEADER`) to its text.
    """
    get_iterations = (
        'ocp_nlp_get(config, capsule->nlp_solver, "sqp_iter", &iterations);'
        if mode != "rti"
        else "/* SQP_RTI: one iteration */"
    )
    return {
        HEADER: Template(template(HEADER)).substitute(name=name),
        SOURCE: Template(template(SOURCE)).substitute(name=name, N=horizon, NP=n_params, get_iterations=get_iterations),
    }


def write_step_sources(directory: Path, name: str, horizon: int, n_params: int, mode: str) -> None:
    """Write the rendered control step (:func:`render`) into ``directory``, beside acados' generated code.

    Parameters
    ----------
    directory : Path
        The solver's folder (it exists).
    name, horizon, n_params, mode
        As :func:`render`.
    """
    for filename, text in render(name, horizon, n_params, mode).items():
        (directory / filename).write_text(text)
