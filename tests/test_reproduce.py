"""``fesmpc reproduce`` end to end: the report's cells are the saved trials' metrics, and its numbers are the
recorded ones (tests/data/report_regression.json, written by tests/data/make_report_regression.py)."""

from __future__ import annotations

import html
import importlib
import importlib.util
import math
import re
from pathlib import Path

import pytest

from fesmpc.analysis import MISSING
from fesmpc.results import TrialResult
from fesmpc.results.chapter import CHAPTER
from fesmpc.workflows.reproduce import ReproduceConfig, reproduce

DATA = Path(__file__).with_name("data")
SHORT = tuple(str(DATA / f"short_{name}.toml") for name in ("regulation", "steps", "disturbance", "fatigue"))
WINDOW_TABLES = {"Table 4.1": "regulation", "Table 4.2": "steps", "Table 4.3": "disturbance"}
WINDOW_ROWS = (("transient RMS ", "transient_rms_deg"), ("SSRMS ", "ssrms_deg"))
FATIGUE_ROWS = (
    ("peak torque", "peak_torque_Nm"),
    ("SSRMS", "ssrms_deg"),
    ("RMS current", "rms_current_mA"),
    ("NT-T integral", "ntt_s"),
)
PLANT_COLUMNS = {"ours (virtual participant)": "virtual", "ours (exact model)": "exact"}
PLANT_NAMES = {"virtual participant": "virtual", "exact model": "exact"}


def _regression():
    spec = importlib.util.spec_from_file_location("make_report_regression", DATA / "make_report_regression.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ----------------------------------------------------------------------------------------- reading the report
def _cells(line: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]


def md_tables(md: str) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Every table of a report.md: caption -> (column headers, rows of cells, the row label first)."""
    lines = md.splitlines()
    found = {}
    for i, ln in enumerate(lines):
        m = re.fullmatch(r"\*\*(.+)\*\*", ln)
        if m and i + 3 < len(lines) and lines[i + 2].startswith("| ") and lines[i + 3].startswith("|:---"):
            rows, j = [], i + 4
            while j < len(lines) and lines[j].startswith("| "):
                rows.append(_cells(lines[j]))
                j += 1
            found[m.group(1)] = (_cells(lines[i + 2]), rows)
    return found


def _first(value):
    """A metric's number: the first (only) window of a list, or the scalar."""
    return value[0] if isinstance(value, list) else value


def assert_printed(text: str, value: float, where: str) -> None:
    """``text`` is ``value`` to 3 significant figures: within half a unit of its last digit, with 3 digits."""
    assert text not in (MISSING, "NaN", ""), f"{where}: no number printed for {value!r}"
    decimals = len(text.split(".")[1]) if "." in text else 0
    assert abs(float(text) - value) <= 0.5 * 10.0**-decimals * (1 + 1e-9), f"{where}: {text} is not {value!r}"
    assert 100 <= abs(float(text)) * 10**decimals <= 1000, f"{where}: {text} does not show 3 significant figures"


def assert_chapter(text: str, value: float, where: str) -> None:
    """The chapter's number as printed: the same number, at least as many digits as the chapter gave."""
    assert float(text) == pytest.approx(value, rel=1e-12), f"{where}: {text} is not the chapter's {value!r}"


def window_cells(found: dict[str, tuple[list[str], list[list[str]]]]):
    """Every cell of Tables 4.1-4.3 as ``(where, text, protocol, participant, column, metric, window)``, with
    ``column`` ``"chapter"``, ``"virtual"`` or ``"exact"``, read from the headers and row labels alone."""
    for number, protocol in WINDOW_TABLES.items():
        [caption] = [c for c in found if c.startswith(number + ":")]
        columns, rows = found[caption]
        for prefix, metric in WINDOW_ROWS:
            for i, row in enumerate(r for r in rows if r[0].startswith(prefix)):
                for header, text in zip(columns[1:], row[1:], strict=True):
                    participant, kind = header.split(": ", 1)
                    column = "chapter" if kind == "chapter (experiment)" else PLANT_COLUMNS[kind]
                    yield f"{caption} / {row[0]} / {header}", text, protocol, participant, column, metric, i


def assert_same_in_html(html_text: str, caption: str, rows: list[list[str]]) -> None:
    table = html_text.split(f"<caption>{html.escape(caption)}</caption>", 1)[1].split("</table>", 1)[0]
    for row in rows:
        tr = (
            f'<tr><th scope="row">{html.escape(row[0])}</th>'
            + "".join(f"<td>{html.escape(c)}</td>" for c in row[1:])
            + "</tr>"
        )
        assert tr in table, (caption, row)


# ----------------------------------------------------------------------------------------- reduced reproduce
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "out"
    paths = reproduce(out, ReproduceConfig(participants=("P1",), protocols=SHORT), progress=False)
    trials = {d.name: TrialResult.load(d) for d in (out / "runs").iterdir()}
    return paths, trials


def test_short_reproduce_runs_each_protocol_file_by_its_name(short_run):
    paths, trials = short_run
    expected = {
        f"{p}_P1_{plant}_nmpc"
        for p in ("regulation", "steps", "disturbance", "fatigue")
        for plant in ("exact", "virtual")
    } | {"fatigue_P1_exact_pid", "fatigue_P1_virtual_pid"}
    assert set(trials) == expected  # the fatigue file also ran the PID
    for name, r in trials.items():
        assert name.startswith(r.metadata["protocol"] + "_P1_") and r.metadata["protocol_source"].endswith(".toml")
    assert trials["steps_P1_exact_nmpc"].series.t[-1] == pytest.approx(8.0 - 0.01)  # the short file, not 35 s
    assert paths["report_md"].is_file() and paths["report_html"].is_file()
    assert len(list((paths["out"] / "figures").glob("*.png"))) == 5  # 3 comparisons, 2 fatigue figures


def test_short_report_window_cells_are_the_trials_metrics(short_run):
    paths, trials = short_run
    found = md_tables(paths["report_md"].read_text(encoding="utf-8"))
    ours = 0
    for where, text, protocol, participant, column, metric, i in window_cells(found):
        assert participant == "P1", where
        if column == "chapter":
            assert_chapter(text, CHAPTER[protocol][metric]["P1"][i], where)
        else:
            assert_printed(text, getattr(trials[f"{protocol}_P1_{column}_nmpc"].metrics, metric)[i], where)
            ours += 1
    assert ours == 2 * (2 + 6 + 2)  # every window of every trial has its cell: 1 + 1, 3 + 3, 1 + 1 windows
    # the row labels name the windows the trials ran (the short files'), not the chapter's
    labels = [row[0] for caption, (_, rows) in found.items() if caption.startswith("Table 4.1") for row in rows]
    w = trials["regulation_P1_exact_nmpc"].metadata["windows"]
    assert (
        labels
        == [
            f"transient RMS {w['transient'][0][0]:g}–{w['transient'][0][1]:g} s [deg]",
            f"SSRMS {w['steady'][0][0]:g}–{w['steady'][0][1]:g} s [deg]",
        ]
        == ["transient RMS 0.5–2 s [deg]", "SSRMS 2–4 s [deg]"]
    )
    html_text = paths["report_html"].read_text(encoding="utf-8")
    for caption, (_, rows) in found.items():
        assert_same_in_html(html_text, caption, rows)


def test_short_report_fatigue_cells_and_findings_are_the_trials(short_run):
    paths, trials = short_run
    md = paths["report_md"].read_text(encoding="utf-8")
    found = md_tables(md)
    for label, plant in PLANT_NAMES.items():
        caption = f"Fatigue, P1, {label}"
        columns, rows = found[caption]
        assert columns == ["metric", "NMPC (ours)", "PID (ours)", "NMPC (chapter)", "PID (chapter)"]
        nmpc, pid = (trials[f"fatigue_P1_{plant}_{c}"].metrics for c in ("nmpc", "pid"))
        for row, (prefix, metric) in zip(rows, FATIGUE_ROWS, strict=True):
            assert row[0].startswith(prefix)
            for text, m in zip(row[1:3], (nmpc, pid)):
                assert_printed(text, _first(getattr(m, metric)), f"{caption} / {row[0]}")
            for text, c in zip(row[3:], ("nmpc", "pid")):
                assert_chapter(text, _first(CHAPTER["fatigue"][c][metric]), f"{caption} / {row[0]}")
        # the findings' verdicts follow from the same numbers
        section = md.split(f"### P1, {label}", 1)[1].split("\n### ", 1)[0]
        verdicts = {
            "PID SSRMS < NMPC SSRMS": pid.ssrms_deg[0] < nmpc.ssrms_deg[0],
            "PID RMS current > NMPC RMS current": pid.rms_current_mA > nmpc.rms_current_mA,
            "NMPC NT-T > PID NT-T": nmpc.ntt_s > pid.ntt_s,
        }
        for finding, holds in verdicts.items():
            [bullet] = [ln for ln in section.splitlines() if ln.startswith(f"- {finding} ")]
            assert (": holds (" in bullet) is holds and (": does not hold (" in bullet) is (not holds), bullet


# ----------------------------------------------------------------------------------------- full regression
def test_full_report_numbers_are_the_recorded_ones(tmp_path, monkeypatch, shared_run):
    """Every number of our columns of Tables 4.1-4.3 and the fatigue tables, against the recorded run.

    Tolerance: relative ``REL_TOL`` = 2e-4 (with an absolute floor of 1e-12 for numbers near zero), chosen from
    the printed precision: 2.5 times below the finest change a reader of the report's 3 significant figures can
    see (5e-4), 5 times above the noise a thousands-step closed loop makes of another library build's last
    bits (4e-5 seen), and one NMPC iteration more or fewer per step moves these numbers by 5e-4 to 5e-3 (the
    reasoning is in tests/data/make_report_regression.py). The printed cells are checked to the printed digit
    below. To regenerate (only for an intended change of the numbers), see the script's docstring.

    The reproduce's trials go through the session's ``shared_run``: run_protocol with the arguments the
    reproduce passes, run once per session (test_experiments runs 16 of these 30 trials already).
    """
    monkeypatch.setattr(importlib.import_module("fesmpc.workflows.reproduce"), "run_protocol", shared_run)
    reg = _regression()
    recorded = reg.load()
    assert recorded["config"] == reg.CONFIG  # the file records the run this test repeats
    want = reg.flatten(recorded["numbers"])
    got = reg.flatten(reg.report_numbers(reg.run_full(tmp_path / "out")))
    assert len(want) == 108 and sorted(got) == sorted(want)  # 60 window cells, 48 fatigue cells
    assert all(v is not None and math.isfinite(v) for v in want.values())
    moved = {
        k: (got[k], want[k])
        for k in want
        if got[k] is None or not math.isclose(got[k], want[k], rel_tol=reg.REL_TOL, abs_tol=reg.ABS_TOL)
    }
    assert not moved, f"{len(moved)} number(s) of the report moved (got, recorded): {moved}"
    # and the report prints them: every cell of our columns of Tables 4.1-4.3
    found = md_tables((tmp_path / "out" / "report.md").read_text(encoding="utf-8"))
    printed = 0
    for where, text, protocol, participant, column, metric, i in window_cells(found):
        if column != "chapter":
            assert_printed(text, want[f"{protocol}/{participant}/{column}/{metric}/{i}"], where)
            printed += 1
    assert printed == 60
