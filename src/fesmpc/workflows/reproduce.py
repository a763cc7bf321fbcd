"""``fesmpc reproduce``: all four protocols for every participant, exact and virtual, with figures and report (and,
asked, the comparison beyond the chapter and the hybrid machine's)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..analysis.figures import plot_comparison, plot_fatigue, save_figure
from ..analysis.report import write_report
from ..experiments.protocols import load_protocol
from ..experiments.run import run_protocol
from ..results import TrialResult, prepare_output_dir
from .compare import ComparisonConfig
from .hybrid import HybridConfig

__all__ = ["ReproduceConfig", "reproduce", "jobs"]


@dataclass(frozen=True)
class ReproduceConfig:
    """What ``fesmpc reproduce`` runs.

    Attributes
    ----------
    participants : tuple of str
        Participants (built-in names or files).
    protocols : tuple of str
        Protocols (built-in names or files); the one named ``fatigue`` runs the NMPC and the PID, the others the
        NMPC.
    plants : tuple of str
        ``exact`` and/or ``virtual``.
    iterations : int
        NMPC gradient iterations per step.
    seed : int
        Seed of the virtual participants.
    overwrite : bool
        Allow a non-empty output folder.
    observers : ComparisonConfig or None
        Also run the comparison beyond the chapter (chapter NMPC, offset-free and fatigue-aware NMPC, PID;
        :mod:`fesmpc.workflows.compare`) and add its section after the chapter's (None: the chapter only).
    hybrid : HybridConfig or None
        Also run the hybrid machine's comparison (stimulation alone, switching, the hybrid NMPC and its
        motor-weight trade-off; :mod:`fesmpc.workflows.hybrid`) and add its section (None: not).
    """

    participants: tuple[str, ...] = ("P1", "P2", "P3")
    protocols: tuple[str, ...] = ("regulation", "steps", "disturbance", "fatigue")
    plants: tuple[str, ...] = ("exact", "virtual")
    iterations: int = 5
    seed: int = 0
    overwrite: bool = False
    observers: ComparisonConfig | None = None
    hybrid: HybridConfig | None = None


def jobs(cfg: ReproduceConfig) -> list[dict[str, Any]]:
    """The trials to run, in order.

    Parameters
    ----------
    cfg : ReproduceConfig
        What to run; each protocol is loaded (a built-in name or a file) to learn its name.

    Returns
    -------
    list of dict
        Per trial ``protocol`` (as given in ``cfg``), ``protocol_name`` (the protocol's ``name``, which the
        report's tables go by), ``participant``, ``plant``, ``controller``. A protocol named ``fatigue`` runs the
        NMPC and the PID, the others the NMPC.

    Raises
    ------
    ProtocolFileError
        If a protocol file is invalid (the message names the field).
    """
    out = []
    for proto in cfg.protocols:
        name = load_protocol(proto).name
        controllers = ("nmpc", "pid") if name == "fatigue" else ("nmpc",)
        for part in cfg.participants:
            for plant in cfg.plants:
                for ctrl in controllers:
                    out.append(
                        {
                            "protocol": proto,
                            "protocol_name": name,
                            "participant": part,
                            "plant": plant,
                            "controller": ctrl,
                        }
                    )
    return out


def _comparison_section(cfg: ComparisonConfig, out: Path, fig_dir: Path, progress: bool) -> list:
    """Run the comparison beyond the chapter; its figures go to ``fig_dir``, its rows to
    ``observers/trials.json``; returns the report section."""
    import json

    from ..analysis.comparison import comparison_blocks, tradeoff_points
    from ..analysis.figures import plot_contenders, plot_fatigue_tradeoff
    from .compare import CONTENDERS, run_comparison

    data = run_comparison(cfg, progress=progress)
    labels = [c[0] for c in CONTENDERS]
    figs: dict[str, list[Path]] = {
        "Steady-state RMS error of every trial, worst window (virtual participant)": save_figure(
            plot_contenders(data.rows, labels), fig_dir / "observers_ssrms"
        ),
    }
    for proto in dict.fromkeys(r["protocol_name"] for r in data.rows):
        runs = [(lab, data.examples[(proto, lab)]) for lab in labels if (proto, lab) in data.examples]
        if runs:
            part = runs[0][1].metadata["participant"]
            figs[f"{proto}: the four controllers, {part}, virtual participant seed {cfg.seeds[0]}"] = save_figure(
                plot_comparison(
                    [r for _, r in runs], labels=[lab for lab, _ in runs], title=f"{proto}: {part}, virtual participant"
                ),
                fig_dir / f"observers_{proto}",
            )
    if data.tradeoff:
        figs["Fatigue protocol: tracking against fatigue as the weight varies"] = save_figure(
            plot_fatigue_tradeoff(tradeoff_points(data.tradeoff)), fig_dir / "fatigue_tradeoff"
        )
    (out / "observers").mkdir(exist_ok=True)
    (out / "observers" / "trials.json").write_text(
        json.dumps({"rows": data.rows, "tradeoff": data.tradeoff}, indent=1), encoding="utf-8"
    )
    return comparison_blocks(data.rows, data.tradeoff, labels, cfg.seeds, figures=figs, out_dir=out)


def _hybrid_section(cfg: HybridConfig, out: Path, fig_dir: Path, progress: bool) -> list:
    """Run the hybrid machine's comparison; its figures go to ``fig_dir``, its rows to ``hybrid/trials.json``;
    returns the report section."""
    import json

    from ..analysis.hybridreport import hybrid_blocks, plot_hybrid, plot_hybrid_tradeoff
    from .hybrid import HYBRID_CONTENDERS, run_hybrid

    data = run_hybrid(cfg, progress=progress)
    labels = [c[0] for c in HYBRID_CONTENDERS]
    figs: dict[str, list[Path]] = {}
    shown = [lab for lab in labels if lab in data.examples]
    if shown:
        part = data.examples[shown[0]].metadata["participant"]
        figs[f"Protocol hybrid, {part}, exact plant: angle, current, motor torque and fitness"] = save_figure(
            plot_hybrid([data.examples[lab] for lab in shown], shown), fig_dir / "hybrid_trials"
        )
    if data.tradeoff:
        figs["Protocol hybrid: the muscle's fitness at the end against the motor's effort"] = save_figure(
            plot_hybrid_tradeoff(data.tradeoff), fig_dir / "hybrid_tradeoff"
        )
    (out / "hybrid").mkdir(exist_ok=True)
    (out / "hybrid" / "trials.json").write_text(
        json.dumps({"rows": data.rows, "tradeoff": data.tradeoff}, indent=1), encoding="utf-8"
    )
    return hybrid_blocks(data.rows, data.tradeoff, labels, figures=figs, out_dir=out)


def reproduce(
    out_dir: str | Path, cfg: ReproduceConfig = ReproduceConfig(), *, progress: bool = True
) -> dict[str, Path]:
    """Run :func:`jobs`, save every trial under ``runs/``, the figures under ``figures/``, and the report.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (must be empty or missing unless ``cfg.overwrite``).
    cfg : ReproduceConfig
        What to run.
    progress : bool
        Show a progress bar.

    Returns
    -------
    dict of str to Path
        ``report_md`` and ``report_html``, the report's files, and ``out``, the folder. Trial folders are named
        ``runs/<protocol name>_<participant name>_<plant>_<controller>``.
    """
    out = prepare_output_dir(out_dir, overwrite=cfg.overwrite)
    todo = jobs(cfg)
    results: list[TrialResult] = []
    t0 = time.perf_counter()
    bar = tqdm(todo, desc="fesmpc reproduce", unit="trial", disable=not progress)
    for job in bar:
        bar.set_postfix_str(f"{job['protocol']} {job['participant']} {job['plant']} {job['controller']}")
        res = run_protocol(
            job["protocol"],
            job["participant"],
            plant=job["plant"],
            controller=job["controller"],
            iterations=cfg.iterations,
            seed=cfg.seed,
        )
        name = f"{job['protocol_name']}_{res.metadata['participant']}_{job['plant']}_{job['controller']}"
        res.save(out / "runs" / name, overwrite=True)
        results.append(res)
    figures: dict[str, list[Path]] = {}
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    by = {
        (r.metadata["protocol"], r.metadata["participant"], r.metadata["plant"], r.metadata["controller"]): r
        for r in results
    }
    names = {"regulation": "Fig. 4.2", "steps": "Fig. 4.3", "disturbance": "Fig. 4.4", "fatigue": "Fig. 4.5"}
    participants = sorted({r.metadata["participant"] for r in results}, key=lambda s: (len(s), s))
    for proto in dict.fromkeys(job["protocol_name"] for job in todo):
        for part in participants:
            if proto == "fatigue":
                for plant in cfg.plants:
                    n, p = by.get((proto, part, plant, "nmpc")), by.get((proto, part, plant, "pid"))
                    if n is not None and p is not None:
                        key = f"{names.get(proto, proto)} ({proto}, {part}, {plant})"
                        figures[key] = save_figure(plot_fatigue(n, p), fig_dir / f"{proto}_{part}_{plant}")
            else:
                runs = [by[(proto, part, plant, "nmpc")] for plant in cfg.plants if (proto, part, plant, "nmpc") in by]
                if runs:
                    key = f"{names.get(proto, proto)} ({proto}, {part})"
                    figures[key] = save_figure(
                        plot_comparison(runs, title=f"{proto}: participant {part}"), fig_dir / f"{proto}_{part}"
                    )
    extra = [] if cfg.observers is None else _comparison_section(cfg.observers, out, fig_dir, progress)
    if cfg.hybrid is not None:
        extra += _hybrid_section(cfg.hybrid, out, fig_dir, progress)
    md, html = write_report(out, results, figures=figures, extra=extra)
    elapsed = time.perf_counter() - t0
    (out / "README.txt").write_text(
        f"fesmpc reproduce: {len(results)} trials in {elapsed:.1f} s.\n"
        "runs/<protocol>_<participant>_<plant>_<controller>/ hold time series, metadata and metrics;\n"
        "figures/ the figures (PNG and SVG); report.md and report.html the tables.\n"
    )
    return {"report_md": md, "report_html": html, "out": out}
