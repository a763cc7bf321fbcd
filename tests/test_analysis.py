"""Figures and report of trial results, on synthetic results with known numbers."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from matplotlib.figure import Figure

from fesmpc.analysis import MISSING, plot_comparison, plot_fatigue, plot_trial, save_figure, tables, write_report
from fesmpc.results import Metrics, TimeSeries, TrialResult
from fesmpc.results.chapter import CHAPTER

DEG = 180 / math.pi
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------------------- synthetic results
def series(
    duration: float = 3.0,
    *,
    dt: float = 0.01,
    ref_deg: float = 40.0,
    rest: float = 0.5,
    true_activation: bool = True,
    phase: float = 0.0,
) -> TimeSeries:
    t = np.arange(0.0, duration, dt)
    theta = np.deg2rad(90.0 - 50.0 * (1 - np.exp(-np.clip(t - rest, 0, None))) + np.sin(3 * t + phase))
    theta_ref = np.where(t >= rest, np.deg2rad(ref_deg), np.nan)
    u = np.clip(0.3 * (t >= rest) + 0.05 * np.sin(t + phase), 0, 1)
    a_est = 0.9 * u
    nan = np.full_like(t, np.nan)
    return TimeSeries(
        t=t,
        theta=theta,
        theta_true=theta,
        theta_ref=theta_ref,
        omega_est=np.gradient(theta, t),
        a_est=a_est,
        a_true=0.95 * u if true_activation else nan,
        mu_true=np.ones_like(t),
        u_cmd=u,
        u=u,
        current_mA=15 + 55 * u,
        torque=np.zeros_like(t),
        step_time=np.full_like(t, 5e-5),
        cost=nan,
        iterations=np.full_like(t, 3.0),
    )


def isometric(duration: float, peak: float, decay: float) -> TimeSeries:
    t = np.arange(0.0, duration, 0.01)
    s = series(duration)
    fields = {name: getattr(s, name) for name in s.__dataclass_fields__}
    fields.update(t=t, torque=peak * (1 - np.exp(-t / 0.1)) * np.exp(-decay * t))
    return TimeSeries(**fields)


def metrics(transient=(14.0,), ssrms=(1.0,), *, current=40.0, ntt=None, peak=None, step_us=None) -> Metrics:
    step = step_us or {"mean": 50.0, "median": 45.0, "p99": 120.0, "max": 300.0}
    return Metrics(list(transient), list(ssrms), current, dict(step), ntt, peak)


def result(
    participant="P1",
    protocol="regulation",
    plant="virtual",
    controller="nmpc",
    seed=0,
    *,
    m=None,
    s=None,
    pre=None,
    post=None,
    **meta,
) -> TrialResult:
    md = {
        "participant": participant,
        "protocol": protocol,
        "plant": plant,
        "controller": controller,
        "seed": seed,
        "controller_settings": {},
        **meta,
    }
    return TrialResult(s if s is not None else series(), m if m is not None else metrics(), md, pre, post)


def fatigue_pair(
    participant="P1",
    *,
    nmpc_ssrms=6.0,
    pid_ssrms=3.5,
    nmpc_current=50.0,
    pid_current=56.0,
    nmpc_ntt=19.0,
    pid_ntt=14.0,
    plant="virtual",
):
    nmpc = result(
        participant,
        "fatigue",
        plant,
        "nmpc",
        s=series(6.0),
        m=metrics(ssrms=(nmpc_ssrms,), current=nmpc_current, ntt=nmpc_ntt, peak=70.0),
        pre=isometric(2.0, 70.0, 0.0),
        post=isometric(30.0, 70.0, 0.03),
    )
    pid = result(
        participant,
        "fatigue",
        plant,
        "pid",
        s=series(6.0, phase=1.0),
        m=metrics(ssrms=(pid_ssrms,), current=pid_current, ntt=pid_ntt, peak=74.0),
        pre=isometric(2.0, 74.0, 0.0),
        post=isometric(30.0, 74.0, 0.05),
    )
    return nmpc, pid


def line(ax, label):
    found = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(found) == 1, [ln.get_label() for ln in ax.get_lines()]
    return found[0]


def md_row(md_text: str, table_caption: str, row_label: str) -> list[str]:
    """Cells of the row ``row_label`` of the Markdown table whose caption starts with ``table_caption``."""
    section = md_text.split(f"**{table_caption}", 1)[1]
    for ln in section.splitlines():
        if ln.startswith("| " + row_label + " |"):
            return [c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]]
    raise AssertionError(f"row {row_label!r} not in table {table_caption!r}")


# ----------------------------------------------------------------------------------------- figures
def test_plot_trial_draws_the_series_in_display_units():
    r = result()
    fig = plot_trial(r)
    assert isinstance(fig, Figure)
    a_angle, a_current, a_act = fig.axes
    assert len(fig.axes) == 3
    angle = line(a_angle, "measured")
    np.testing.assert_array_equal(angle.get_xdata(), r.series.t)
    np.testing.assert_allclose(angle.get_ydata(), r.series.theta * DEG)
    ref = line(a_angle, "reference")
    assert ref.get_linestyle() == "--"
    np.testing.assert_allclose(ref.get_ydata(), r.series.theta_ref * DEG, equal_nan=True)
    assert np.isnan(ref.get_ydata()[0]) and ref.get_ydata()[-1] == pytest.approx(40.0)
    np.testing.assert_allclose(line(a_current, "current").get_ydata(), r.series.current_mA)
    np.testing.assert_allclose(line(a_act, "estimated").get_ydata(), r.series.a_est)
    np.testing.assert_allclose(line(a_act, "true").get_ydata(), r.series.a_true)
    # shared time axis, units everywhere
    assert a_angle.get_shared_x_axes().joined(a_angle, a_act)
    assert a_act.get_xlabel() == "time [s]"
    assert [a.get_ylabel() for a in fig.axes] == ["knee angle [deg]", "stimulation current [mA]", "activation [-]"]


def test_plot_trial_without_true_activation_and_into_given_axes():
    r1, r2 = result(s=series(true_activation=False)), result(plant="exact", s=series(phase=0.5))
    fig = plot_trial(r1, label="A")
    assert [ln.get_label() for ln in fig.axes[2].get_lines()] == ["A: estimated"]
    same = plot_trial(r2, ax=fig.axes, label="B")
    assert same is fig and len(fig.axes) == 3
    a_angle = fig.axes[0]
    np.testing.assert_allclose(line(a_angle, "B").get_ydata(), r2.series.theta * DEG)
    # the identical reference is drawn once
    assert [ln.get_label() for ln in a_angle.get_lines()] == ["A", "reference (A)", "B"]
    assert line(a_angle, "A").get_color() != line(a_angle, "B").get_color()
    with pytest.raises(ValueError, match="sequence of 3 Axes, got 2"):
        plot_trial(r1, ax=fig.axes[:2])


def test_plot_comparison_overlays_with_default_labels():
    sim, exp = result(plant="exact"), result(plant="virtual", s=series(phase=2.0))
    fig = plot_comparison([sim, exp])
    assert len(fig.axes) == 3
    a_angle, a_current, a_act = fig.axes
    np.testing.assert_allclose(line(a_angle, "exact model").get_ydata(), sim.series.theta * DEG)
    np.testing.assert_allclose(line(a_angle, "virtual participant").get_ydata(), exp.series.theta * DEG)
    line(a_angle, "reference")  # one shared reference
    np.testing.assert_allclose(line(a_current, "virtual participant").get_ydata(), exp.series.current_mA)
    np.testing.assert_allclose(line(a_act, "exact model: true").get_ydata(), sim.series.a_true)
    for a in fig.axes:
        assert a.get_legend() is not None
    assert fig.get_suptitle() == "P1, regulation"
    # labels distinguish results of the same plant; explicit labels are checked
    fig2 = plot_comparison([result(controller="nmpc"), result(controller="pid")], title="T")
    assert {ln.get_label() for ln in fig2.axes[1].get_lines()} == {
        "virtual participant, NMPC",
        "virtual participant, PID",
    }
    assert fig2.get_suptitle() == "T"
    with pytest.raises(ValueError, match="one entry per result"):
        plot_comparison([sim, exp], labels=["only one"])
    with pytest.raises(ValueError, match="at least one"):
        plot_comparison([])


def test_plot_fatigue_normalises_torque():
    nmpc, pid = fatigue_pair()
    fig = plot_fatigue(nmpc, pid)
    a_pre, a_reg, a_post = fig.axes
    pre = line(a_pre, "NMPC (peak 70.0 N m)")
    np.testing.assert_allclose(pre.get_ydata(), nmpc.isometric_pre.torque / 70.0)
    np.testing.assert_allclose(line(a_pre, "PID (peak 74.0 N m)").get_ydata(), pid.isometric_pre.torque / 74.0)
    np.testing.assert_allclose(line(a_reg, "PID").get_ydata(), pid.series.theta * DEG)
    line(a_reg, "reference")
    post = line(a_post, "NMPC (NT-T = 19.0 s)")
    np.testing.assert_allclose(post.get_ydata(), nmpc.isometric_post.torque / 70.0)  # by the pre-test peak
    line(a_post, "PID (NT-T = 14.0 s)")
    assert all("[s]" in a.get_xlabel() for a in fig.axes) and all("[" in a.get_ylabel() for a in fig.axes)
    with pytest.raises(ValueError, match="no isometric_post"):
        plot_fatigue(nmpc, result("P1", "fatigue", controller="pid", pre=isometric(2.0, 70.0, 0.0)))


def test_plot_fatigue_integrates_ntt_when_not_recorded():
    """Without ``metrics.ntt_s`` the legend shows the metric's own integral: each sample held for one period."""
    nmpc, pid = fatigue_pair()
    bare = TrialResult(nmpc.series, metrics(peak=70.0), nmpc.metadata, nmpc.isometric_pre, nmpc.isometric_post)
    expected = float(np.sum(nmpc.isometric_post.torque / 70.0) * 0.01)  # sampled every 10 ms
    fig = plot_fatigue(bare, pid)
    line(fig.axes[2], f"NMPC (NT-T = {expected:.1f} s)")
    # a flat test at the peak, 4 samples 0.25 s apart: the rectangle rule gives 1.0 s (a trapezoid 0.75 s)
    flat = isometric(1.0, 70.0, 0.0)
    fields = {name: getattr(flat, name) for name in flat.__dataclass_fields__}
    fields = {k: v[::25] for k, v in fields.items()} | {"torque": np.full(4, 70.0)}
    coarse = TimeSeries(**fields)
    assert len(coarse) == 4 and np.allclose(np.diff(coarse.t), 0.25)
    bare = TrialResult(nmpc.series, metrics(peak=70.0), nmpc.metadata, nmpc.isometric_pre, coarse)
    line(plot_fatigue(bare, pid).axes[2], "NMPC (NT-T = 1.0 s)")


def test_save_figure_writes_png_and_svg_reproducibly(tmp_path):
    paths = save_figure(plot_trial(result()), tmp_path / "sub" / "fig4.2")
    assert [p.name for p in paths] == ["fig4.2.png", "fig4.2.svg"]
    png, svg = (p.read_bytes() for p in paths)
    assert png.startswith(PNG_MAGIC) and len(png) > 1000
    assert b"<svg" in svg[:2000] and svg.rstrip().endswith(b"</svg>")
    again = save_figure(plot_trial(result()), tmp_path / "again")
    assert again[0].read_bytes() == png and again[1].read_bytes() == svg


# ----------------------------------------------------------------------------------------- tables and report
def window_results():
    return [
        result("P2", "steps", "virtual", m=metrics((12.1, 7.5, 11.9), (0.81, 1.7, 2.2))),
        result("P2", "steps", "exact", m=metrics((11.0, 7.0, 11.0), (0.10, 0.20, 0.30))),
        result("P1", "regulation", "virtual", m=metrics((13.0,), (0.7,))),
        result("P1", "regulation", "virtual", seed=1, m=metrics((15.0,), (0.9,))),
        result("P1", "regulation", "virtual", controller="pid", m=metrics((99.0,), (99.0,))),
    ]


def test_tables_place_chapter_and_our_numbers():
    t = tables(window_results())
    steps = t["steps"]["P2"]
    assert steps["chapter"]["ssrms_deg"] == [0.920, 1.89, 2.51]
    assert steps["chapter"]["transient_rms_deg"] == [13.0, 8.40, 12.7]
    assert steps["virtual"]["ssrms_deg"] == [0.81, 1.7, 2.2]
    assert steps["virtual"]["transient_rms_deg"] == [12.1, 7.5, 11.9]
    assert steps["exact"]["ssrms_deg"] == [0.10, 0.20, 0.30]
    assert t["steps"]["P1"]["virtual"] is None and t["disturbance"]["P2"]["exact"] is None
    # two seeds in one cell: their mean; the PID run is not in the NMPC table
    reg = t["regulation"]["P1"]["virtual"]
    assert reg["transient_rms_deg"] == [14.0] and reg["ssrms_deg"] == pytest.approx([0.8]) and reg["runs"] == 2
    assert t["regulation"]["P1"]["chapter"] == {"transient_rms_deg": [14.4], "ssrms_deg": [0.841]}
    assert set(t["regulation"]) == {"P1", "P2"} and t["fatigue"] == {}
    # the chapter's numbers are copies
    t["steps"]["P2"]["chapter"]["ssrms_deg"][0] = -1.0
    assert CHAPTER["steps"]["ssrms_deg"]["P2"][0] == 0.920


def test_report_cells(tmp_path):
    md_path, html_path = write_report(tmp_path / "out", window_results())
    assert (md_path.name, html_path.name) == ("report.md", "report.html")
    md = md_path.read_text()
    cols = md_row(md, "Table 4.2", "metric, window")
    assert cols[:4] == [
        "metric, window",
        "P1: chapter (experiment)",
        "P1: ours (virtual participant)",
        "P1: ours (exact model)",
    ]
    assert cols[4:7] == ["P2: chapter (experiment)", "P2: ours (virtual participant)", "P2: ours (exact model)"]
    row = md_row(md, "Table 4.2", "SSRMS 10–15 s [deg]")
    assert row[1:] == ["1.15", MISSING, MISSING, "0.920", "0.810", "0.100"]
    row = md_row(md, "Table 4.2", "transient RMS 15–20 s [deg]")
    assert row[4:] == ["8.40", "7.50", "7.00"]
    row = md_row(md, "Table 4.1", "SSRMS 10–30 s [deg]")
    assert row[1:4] == ["0.841", "0.800", MISSING]
    assert md_row(md, "Table 4.3", "transient RMS 5–10 s [deg]")[1] == "17.07"
    assert "ours is their mean: P1, virtual participant: 2 runs (seeds 0, 1)" in md
    html_text = html_path.read_text()
    assert html_text.count("<table>") == 4 and "<td>0.920</td>" in html_text and "<td>0.810</td>" in html_text
    assert '<th colspan="3">P2</th>' in html_text


def test_report_header_and_html_is_standalone_and_escaped(tmp_path):
    rs = [
        result("<P&4>", "regulation", "virtual", versions={"fesmpc": "0.1.0", "numpy": "2.0"}),
        result("P1", "regulation", "exact", seed=7),
    ]
    md_path, html_path = write_report(tmp_path, rs)
    html_text, md = html_path.read_text(), md_path.read_text()
    assert html_text.startswith("<!DOCTYPE html>") and "<style>" in html_text
    assert not re.search(r"<link|<script|src=\"https?:|href=\"https?:", html_text)
    assert "&lt;P&amp;4&gt;" in html_text and "<P&4>" not in html_text
    assert r"\<P&4>" in md and not re.search(r"(?<!\\)<P", md)  # no raw tag opening in the Markdown
    assert "fesmpc version: 0.1.0" in md and "Other versions: numpy 2.0" in md and "Seeds: 0, 7" in md
    assert "Plants: virtual participant, exact model" in md and "Controllers: NMPC" in md
    # same input, same bytes
    again = write_report(tmp_path / "again", rs)
    assert again[0].read_bytes() == md_path.read_bytes() and again[1].read_bytes() == html_path.read_bytes()


@pytest.mark.parametrize(
    "case, overall, verdicts",
    [
        ("chapter-like", "findings hold for P1, virtual participant: 3 of 3 hold", ["holds"] * 3),
        (
            "reversed",
            "findings do not hold for P1, virtual participant: 1 of 3 hold",
            ["does not hold", "holds", "does not hold"],
        ),
    ],
)
def test_fatigue_findings_are_computed(tmp_path, case, overall, verdicts):
    if case == "chapter-like":
        pair = fatigue_pair(
            nmpc_ssrms=6.0, pid_ssrms=3.5, nmpc_current=50.0, pid_current=56.0, nmpc_ntt=19.0, pid_ntt=14.0
        )
    else:
        pair = fatigue_pair(
            nmpc_ssrms=3.0, pid_ssrms=4.0, nmpc_current=50.0, pid_current=56.0, nmpc_ntt=12.0, pid_ntt=14.0
        )
    t = tables(pair)["fatigue"]["P1"]
    assert t["chapter"]["nmpc"]["ntt_s"] == 19.1 and t["exact"] is None
    assert t["virtual"]["findings"]["all_hold"] is (case == "chapter-like")
    assert t["virtual"]["nmpc"]["peak_torque_Nm"] == 70.0 and t["virtual"]["pid"]["ntt_s"] == 14.0
    md = write_report(tmp_path, pair)[0].read_text()
    assert overall in md
    bullets = [ln for ln in md.splitlines() if ln.startswith("- ") and (" > " in ln or " < " in ln)]
    got = [re.search(r": (holds|does not hold) \(", ln).group(1) for ln in bullets]
    assert got == verdicts
    row = md_row(md, "Fatigue, P1, virtual participant", "NT-T integral, post-regulation test [s]")
    assert row[1:] == (["19.0", "14.0"] if case == "chapter-like" else ["12.0", "14.0"]) + ["19.1", "14.2"]
    assert md_row(md, "Fatigue, P1, virtual participant", "peak torque, pre-regulation test [N m]")[1:] == [
        "70.0",
        "74.0",
        "69.6",
        "73.9",
    ]


def test_fatigue_without_pid_cannot_be_checked(tmp_path):
    nmpc, _ = fatigue_pair()
    md = write_report(tmp_path, [nmpc])[0].read_text()
    assert "cannot be checked for P1, virtual participant: no PID result" in md
    assert tables([nmpc])["fatigue"]["P1"]["virtual"]["findings"] is None


def test_computation_time(tmp_path):
    rs = [
        result(m=metrics(step_us={"mean": 40.0, "median": 30.0, "p99": 100.0, "max": 400.0})),
        result(plant="exact", m=metrics(step_us={"mean": 60.0, "median": 50.0, "p99": 200.0, "max": 300.0})),
        result(controller="pid", m=metrics(step_us={"mean": 1.0, "median": 1.0, "p99": 1.0, "max": 1.0})),
    ]
    ct = tables(rs)["computation_time"]
    assert ct["chapter_mean_ms"] == 2.0 and len(ct["trials"]) == 2
    assert ct["summary_us"] == {"mean": 50.0, "median": 40.0, "p99": 200.0, "max": 400.0}
    md = write_report(tmp_path, rs)[0].read_text()
    assert md_row(md, "NMPC time per controller step", "ours: all 2 NMPC trial(s)")[1:] == [
        "0.0500",
        "0.0400",
        "0.200",
        "0.400",
    ]
    assert md_row(md, "NMPC time per controller step", "chapter (average)")[1:] == ["2.0"] + [MISSING] * 3
    timing = {"mean": 20.0, "median": 18.0, "p99": 35.0, "max": 90.0, "source": "bench, 1200 steps"}
    assert tables(rs, timing=timing)["computation_time"]["summary_us"]["p99"] == 35.0
    md = write_report(tmp_path, rs, timing=timing)[0].read_text()
    assert md_row(md, "NMPC time per controller step", "ours: bench, 1200 steps")[1] == "0.0200"
    assert "(ours / chapter = 0.0100)" in md
    with pytest.raises(ValueError, match=r"missing \['p99'\]"):
        tables(rs, timing={"mean": 1.0, "median": 1.0, "max": 1.0})


def test_every_figure_is_referenced_in_both_files(tmp_path):
    out = tmp_path / "out"
    fig_paths = save_figure(plot_trial(result()), out / "figures" / "fig_4_2")
    fat_paths = save_figure(plot_fatigue(*fatigue_pair()), out / "figures" / "fig_4_5")
    figures = {"Fig. 4.2: regulation": fig_paths, "Fig. 4.5: fatigue": [p.relative_to(out) for p in fat_paths]}
    md_path, html_path = write_report(out, [result()], figures=figures)
    md, html_text = md_path.read_text(), html_path.read_text()
    for rel in ("figures/fig_4_2.png", "figures/fig_4_2.svg", "figures/fig_4_5.png", "figures/fig_4_5.svg"):
        assert rel in md and rel in html_text, rel
    assert "![Fig. 4.2: regulation](figures/fig_4_2.png)" in md
    assert '<img src="figures/fig_4_5.png" alt="Fig. 4.5: fatigue">' in html_text
    assert '<a href="figures/fig_4_2.svg">fig_4_2.svg</a>' in html_text
    with pytest.raises(FileNotFoundError, match="nope.png"):
        write_report(out, [result()], figures={"x": [out / "nope.png"]})


def test_save_figure_closes_pyplot_figures(tmp_path):
    import matplotlib.pyplot as plt  # a dependency of fesmpc

    fig, axes = plt.subplots(3, 1)
    assert plot_trial(result(), ax=axes) is fig
    assert fig.number in plt.get_fignums()
    save_figure(fig, tmp_path / "fig")
    assert fig.number not in plt.get_fignums()


def test_step_time_stats_leave_out_samples_without_a_controller_step():
    from fesmpc.results.metrics import step_time_stats_us

    s = series()
    st = np.linspace(1e-5, 1e-4, len(s.t))
    on = np.isfinite(s.theta_ref)
    st[np.flatnonzero(on)[[3, 40]]] = np.nan  # two samples with a sensor fault: the controller did not run
    fields = {name: getattr(s, name) for name in s.__dataclass_fields__} | {"step_time": st}
    stats = step_time_stats_us(TimeSeries(**fields))
    kept = st[on & np.isfinite(st)] * 1e6
    assert stats == pytest.approx(
        {"mean": kept.mean(), "median": np.median(kept), "p99": np.percentile(kept, 99), "max": kept.max()}
    )


def test_report_says_the_virtual_participant_is_calibrated(tmp_path):
    """Beside the chapter's numbers, the report says the virtual column was tuned to them (Markdown and HTML)."""
    import html

    from fesmpc.model.participants import builtin_participants, load_participant

    note = (
        "The virtual participant's 3 % static parameter spread was chosen so that its steady-state offsets are "
        "of the chapter's order: that column is calibrated to the chapter, not predicted."
    )
    md_path, html_path = write_report(tmp_path, window_results())
    paragraphs = md_path.read_text().split("\n\n")
    intro = next(i for i, p in enumerate(paragraphs) if p.startswith("The chapter's numbers are its experiments"))
    assert paragraphs[intro + 1] == note  # right after the paragraph that explains the columns
    html_text = html_path.read_text()
    assert f"<p>{html.escape(note)}</p>" in html_text
    assert html_text.index(html.escape(note)) < html_text.index("<table>")
    # the sentence's number is the built-in participants' spread
    names = builtin_participants()
    assert {"P1", "P2", "P3"} <= set(names)
    assert all(load_participant(n).virtual.static_spread == 0.03 for n in names)
