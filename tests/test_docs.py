"""The documentation stays true: the README is a landing page whose links resolve, every command and option
the pages show exists, every Python block on them runs, no docstring names a file the repository lacks, the
rig page's safety table names every event the code logs, and the built site renders in chromium with its
figures (the site is built by ``.ci/run`` before the tests: ``python -m sphinx -W ... docs docs/_build/html``).
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np
import pytest

from browser import chromium
from fesmpc import cli
from fesmpc.devices.base import FAULT_KINDS

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
SITE = DOCS / "_build" / "html"
PAGES = sorted(DOCS.glob("*.md"))
README = REPO / "README.md"
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _blocks(path: Path, *langs: str) -> list[str]:
    return [body for lang, body in FENCE.findall(path.read_text()) if lang in langs]


# ---------------------------------------------------------------------------------------------- the README
def test_readme_is_a_landing_page_under_150_lines_whose_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) < 150
    targets = LINK.findall(text)
    assert len(targets) >= 10  # the table of what it can do links into the docs
    missing = []
    for target in targets:
        if target.startswith(("http://", "https://", "#")):
            continue
        path = target.split("#", 1)[0]
        if not (REPO / path).exists():
            missing.append(target)
    assert not missing, f"README links to files the repository lacks: {missing}"
    # the two quick-start commands, and nothing else, in its first shell block
    first = _blocks(README, "bash")[0].strip().splitlines()
    assert len(first) == 2 and first[0].startswith("pip install . && fesmpc reproduce")


# ---------------------------------------------------------------------------------------------- commands
def _fesmpc_commands(text: str) -> list[str]:
    """Every ``fesmpc ...`` command in ``text``'s shell blocks and inline code spans."""
    chunks = [body for lang, body in FENCE.findall(text) if lang in ("bash", "sh", "console")]
    chunks += re.findall(r"`(fesmpc [^`]+)`", text)
    out = []
    for chunk in chunks:
        for line in chunk.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0]
            for part in re.split(r"&&|\|\||;|(?<![\\\[ ])\|(?! )|&\s*$|\s&\s", line):
                part = part.strip().lstrip("(").strip()
                if part.startswith("fesmpc ") or part == "fesmpc":
                    out.append(part)
    return out


def _help(argv: list[str]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--help"])
    assert exc.value.code == 0, f"fesmpc {' '.join(argv)} --help failed"
    return buf.getvalue()


def _subcommands(help_text: str) -> set[str]:
    """The sub-commands a ``--help`` lists (under its positional argument, indented by four)."""
    if "positional arguments:" not in help_text:
        return set()
    section = help_text.split("positional arguments:", 1)[1].split("options:", 1)[0]
    return set(re.findall(r"^    ([a-z][\w-]*)", section, re.M))


def test_every_command_and_option_the_docs_show_exists():
    sources = [README, *PAGES]
    commands = [(src.name, c) for src in sources for c in _fesmpc_commands(src.read_text())]
    assert len(commands) > 60  # the pages show many; a parser that found none would pass anything
    top = _subcommands(_help([]))
    assert {"run", "reproduce", "rig-sim", "log", "study"} <= top
    helps: dict[tuple[str, ...], str] = {}
    problems = []
    for where, command in commands:
        words = command.split()[1:]
        if not words or words[0].startswith("--"):
            options = re.findall(r"--[a-zA-Z][\w-]*", command)
            problems += [f"{where}: {command!r}: fesmpc has no {o}" for o in options if o not in _help([])]
            continue
        sub = [words[0]]
        if sub[0] not in top:
            problems.append(f"{where}: {command!r}: no command {sub[0]!r}")
            continue
        if sub[0] not in helps:
            helps[tuple(sub)] = _help(sub)
        nested = _subcommands(helps[tuple(sub)])
        if nested and len(words) > 1 and words[1] in nested:
            sub.append(words[1])
            helps.setdefault(tuple(sub), _help(sub))
        text = helps[tuple(sub)]
        for option in re.findall(r"(?<![\w-])--[a-zA-Z][\w-]*", command):
            if not re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", text):
                problems.append(f"{where}: {command!r}: `fesmpc {' '.join(sub)}` has no {option}")
    assert not problems, "\n".join(problems)


def test_the_command_checker_catches_a_wrong_option_and_a_wrong_command(tmp_path):
    page = "```bash\nfesmpc run steps --participant P1 --no-such-option 3\nfesmpc runn steps\n```\n"
    commands = _fesmpc_commands(page)
    assert commands == ["fesmpc run steps --participant P1 --no-such-option 3", "fesmpc runn steps"]
    run_help = _help(["run"])
    assert "--participant" in run_help and "--no-such-option" not in run_help
    assert "runn" not in _subcommands(_help([]))


# ---------------------------------------------------------------------------------------------- code blocks
@pytest.mark.parametrize("page", [p for p in [README, *PAGES] if _blocks(p, "python")], ids=lambda p: p.name)
def test_every_python_block_on_a_page_runs(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a block that writes files writes them here
    namespace: dict[str, object] = {"__name__": "__docs__"}
    for i, block in enumerate(_blocks(page, "python")):
        code = compile(block, f"{page.name}, python block {i + 1}", "exec")
        with contextlib.redirect_stdout(io.StringIO()):
            exec(code, namespace)  # noqa: S102 - the page's own example, which is the point


# ---------------------------------------------------------------------------------------------- references
PATH_REF = re.compile(r"(?<![\w/.-])((?:shared/)?(?:docs|spec|src|tests|benchmarks|examples|tools)/[\w./-]*[\w])")


def test_no_docstring_or_comment_names_a_file_the_repository_lacks():
    missing = []
    files = [*(REPO / "src").rglob("*.py"), *(REPO / "src").rglob("*.toml"), *(REPO / "benchmarks").glob("*.py")]
    for path in files:
        for ref in PATH_REF.findall(path.read_text()):
            if "*" in ref or "{" in ref:
                continue
            if not (REPO / ref.rstrip(".")).exists():
                missing.append(f"{path.relative_to(REPO)}: {ref}")
    assert not missing, "\n".join(missing)


def _logged_event_kinds() -> set[str]:
    """Every event kind the supervisor, the loop, the rigs and the drivers log, read from the source."""
    rt = REPO / "src" / "fesmpc" / "runtime"
    dev = REPO / "src" / "fesmpc" / "devices"
    kinds: set[str] = set()
    for name in ("safety.py", "loop.py", "pacing.py", "motor_guard.py"):
        src = (rt / name).read_text()
        kinds |= set(re.findall(r"event\(\s*[\w.]+,\s*[\w.]+,\s*\"([a-z_]+)\"", src))
        kinds |= set(re.findall(r"problem = \(\s*\"([a-z_]+)\"", src))
    kinds |= {f"device_{k}" for k in FAULT_KINDS}
    # a rig's own incidents reach the log as rig_<kind> (SessionLoop.rig_events)
    for path in (rt / "udp.py", dev / "encoder.py"):
        kinds |= {f"rig_{k}" for k in re.findall(r"_event\(\s*\"([a-z_]+)\"", path.read_text())}
    for path in (rt / "hardware.py", dev / "lsl.py", dev / "nidaq.py"):
        kinds |= {f"rig_{k}" for k in re.findall(r"\"kind\": \"([a-z_]+)\"", path.read_text())}
    return kinds


#: Events that are not a safety rule's: the session's own record (stated on the log format page).
INFORMATIONAL = {"rig_connected", "rig_protocol_version"}


def test_the_rig_page_states_every_safety_rule_with_the_event_it_logs():
    kinds = _logged_event_kinds()
    # the reading found what it must: one of each source
    assert {"current_limit", "slew_limit", "sensor_stale", "angle_guard", "controller_failure"} <= kinds
    assert {"device_electrode", "rig_rig_watchdog", "rig_sensor_gap", "motor_slew", "emergency_stop"} <= kinds
    table = (DOCS / "rig.md").read_text()
    table = table[table.index("## Safety rules") : table.index("## A network rig")]
    documented = set(re.findall(r"`([a-z_]+)`", table))
    missing = sorted(kinds - documented - INFORMATIONAL)
    assert not missing, f"events the code logs that the rig page's safety table does not state: {missing}"
    # and the other way: the table's event column names only events the code logs
    column = {
        k
        for row in table.splitlines()
        if row.startswith("| ")
        for k in re.findall(r"`([a-z_]+)`", row.split(" | ")[-1])
    }
    assert column and not column - kinds, f"events on the rig page that the code never logs: {sorted(column - kinds)}"
    for kind in INFORMATIONAL:
        assert kind.removeprefix("rig_") in (DOCS / "log-format.md").read_text()


def test_the_log_format_page_names_every_column_with_its_csv_name():
    from fesmpc.results.series import COLUMNS

    text = (DOCS / "log-format.md").read_text()
    for name, col, _ in COLUMNS:
        assert re.search(rf"^\| `{name}` \| `{col}` \|", text, re.M), name


def test_the_benchmarks_page_lists_every_benchmark():
    text = (DOCS / "benchmarks.md").read_text()
    scripts = sorted(p.name for p in (REPO / "benchmarks").glob("bench_*.py"))
    assert scripts and all(f"benchmarks/{s}" in text for s in scripts)
    words = {6: "six", 7: "seven", 8: "eight", 9: "nine", 10: "ten", 11: "eleven", 12: "twelve"}
    assert f"holds {words[len(scripts)]} scripts" in text


# ---------------------------------------------------------------------------------------------- the site
def _site_pages() -> list[Path]:
    gallery = sorted(p.stem for p in (REPO / "examples").glob("plot_*.py"))
    assert len(gallery) >= 7
    api = [f"generated/fesmpc.{name}.html" for name in ("run_protocol", "NMPC", "GradientProjection")]
    return [
        SITE / "index.html",
        *(SITE / p for p in api),
        SITE / "auto_examples" / "index.html",
        *(SITE / "auto_examples" / f"{g}.html" for g in gallery),
    ]


@pytest.fixture(scope="module")
def site_browser():
    if not (SITE / "index.html").exists():
        if os.environ.get("FESMPC_REQUIRE_DOCS"):
            pytest.fail(f"the docs site is not built in {SITE} (.ci/run builds it before the tests)")
        pytest.skip("the docs site is not built: python -m sphinx -W --keep-going -b html docs docs/_build/html")
    with chromium() as b:
        yield b


def _png_pixels(data: bytes) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(io.BytesIO(data), format="png")[..., :3]


def test_the_site_renders_its_pages_with_their_figures(site_browser):
    pages = _site_pages()
    absent = [str(p.relative_to(SITE)) for p in pages if not p.exists()]
    assert not absent, f"pages missing from the built site: {absent}"
    page = site_browser.new_page(viewport={"width": 1280, "height": 900})
    try:
        page.goto("about:blank")
        blank = _png_pixels(page.screenshot(full_page=False))
        for path in pages:
            page.goto(path.as_uri(), wait_until="load")
            name = str(path.relative_to(SITE))
            images = page.evaluate(
                "Array.from(document.images).map(i => ({src: i.getAttribute('src'), ok: i.complete && "
                "i.naturalWidth > 0, cls: i.className}))"
            )
            broken = [i["src"] for i in images if not i["ok"]]
            assert not broken, f"{name}: images that did not load: {broken}"
            shot = _png_pixels(page.screenshot(full_page=False))
            assert shot.shape == blank.shape
            differs = np.abs(shot - blank).max(axis=-1) > 0.1
            assert differs.mean() > 0.02, f"{name}: the page looks blank"
            title = page.title()
            if name.startswith("generated/"):
                obj = name.removeprefix("generated/fesmpc.").removesuffix(".html")
                assert obj in title
                assert page.locator("dl.py").count() >= 1 and "Parameters" in page.inner_text("main")
            if name.startswith("auto_examples/plot_"):
                figures = [i for i in images if "sphx-glr" in (i["cls"] or "")]
                assert figures, f"{name}: the example rendered no figure"
            if name == "index.html":
                assert any("steps_P1" in (i["src"] or "") for i in images)
    finally:
        page.close()


def test_the_site_check_sees_a_blank_page_and_a_broken_image(site_browser, tmp_path):
    (tmp_path / "blank.html").write_text("<html><body></body></html>")
    (tmp_path / "broken.html").write_text("<html><body><p>text</p><img src='missing.png'></body></html>")
    page = site_browser.new_page(viewport={"width": 1280, "height": 900})
    try:
        page.goto("about:blank")
        blank = _png_pixels(page.screenshot())
        page.goto((tmp_path / "blank.html").as_uri())
        assert (np.abs(_png_pixels(page.screenshot()) - blank).max(axis=-1) > 0.1).mean() <= 0.02
        page.goto((tmp_path / "broken.html").as_uri(), wait_until="load")
        ok = page.evaluate("Array.from(document.images).map(i => i.complete && i.naturalWidth > 0)")
        assert ok == [False]
    finally:
        page.close()
