"""Population studies: the seeded sampler, study files and keys, the same rows on one process, two local
workers and a real Dask cluster (scheduler and workers started here on 127.0.0.1), resume after a kill, failed
trials as rows, the chapter's participants reproducing ``reproduce``, and the summary report."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from fesmpc.errors import InputError
from fesmpc.model import KneeModel, UnreachableAngleError
from fesmpc.studies import ResultStore, load_study, population_from_dict, run_study, study_from_dict
from fesmpc.studies.population import PopulationFileError
from fesmpc.studies.study import EXAMPLE, StudyFileError
from fesmpc.workflows.reproduce import ReproduceConfig, jobs

SHORT = """name = "short"
duration_s = 8.0
reference = [[1.0, 40.0]]
[windows]
transient = [[1.0, 4.0]]
steady = [[4.0, 8.0]]
"""


def _population(size=4, seed=3, **extra):
    pop = {
        "name": "pop",
        "base": "P1",
        "size": size,
        "seed": seed,
        "parameters": {
            "Fmax": {"dist": "normal", "mean": 1161.4, "sd": 100.0, "low": 950.0, "high": 1400.0},
            "Ta": {"dist": "lognormal", "median": 0.16, "sigma": 0.2},
            "delay_s": {"dist": "uniform", "low": 0.0, "high": 0.04},
        },
    }
    pop.update(extra)
    return pop


def _study(tmp_path, population=None, controllers=None, **extra):
    (tmp_path / "short.toml").write_text(SHORT)
    data = {
        "name": "t",
        "population": population or _population(),
        "protocols": ["short.toml"],
        "plant": "virtual",
        "seeds": [0],
        "controller": controllers or [{"kind": "nmpc", "iterations": 2}, {"kind": "pid"}],
    }
    data.update(extra)
    return study_from_dict(data, "test", tmp_path)


def _comparable(rows):
    """Rows by key, NaN made comparable (identical results, wherever they ran)."""

    def norm(v):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        if isinstance(v, list):
            return [norm(x) for x in v]
        return v

    return {r["key"]: {k: norm(v) for k, v in r.items()} for r in rows}


# ---------------------------------------------------------------------------------------------- population
def test_the_sampler_is_seeded_truncated_and_follows_its_distributions():
    pop = population_from_dict(_population(size=3000, seed=5, correlations={"Fmax,Ta": 0.6}))
    a, b = pop.sample(), population_from_dict(_population(size=3000, seed=5, correlations={"Fmax,Ta": 0.6})).sample()
    assert [m.values for m in a] == [m.values for m in b]
    assert [m.values for m in a] != [m.values for m in population_from_dict(_population(size=3000, seed=6)).sample()]
    fmax = np.array([m.values["Fmax"] for m in a])
    ta = np.array([m.values["Ta"] for m in a])
    delay = np.array([m.values["delay_s"] for m in a])
    assert fmax.min() >= 950.0 and fmax.max() <= 1400.0  # truncated, never outside
    assert np.median(ta) == pytest.approx(0.16, rel=0.03)  # lognormal median
    assert np.std(np.log(ta)) == pytest.approx(0.2, rel=0.06)
    assert delay.min() >= 0.0 and delay.max() <= 0.04 and np.mean(delay) == pytest.approx(0.02, rel=0.05)
    # the correlation is that of the normal scores (a Gaussian copula)
    d = stats.truncnorm((950 - 1161.4) / 100, (1400 - 1161.4) / 100, loc=1161.4, scale=100)
    z_f = stats.norm.ppf(d.cdf(fmax))
    z_t = (np.log(ta) - math.log(0.16)) / 0.2
    assert np.corrcoef(z_f, z_t)[0, 1] == pytest.approx(0.6, abs=0.04)


def test_a_member_is_the_base_with_its_values():
    m = population_from_dict(_population(size=2)).sample()[1]
    p = m.participant()
    assert p.params.Fmax == m.values["Fmax"] and p.params.Ta == m.values["Ta"]
    assert p.virtual.delay_s == m.values["delay_s"] and p.virtual.param_spread == 0 and p.virtual.static_spread == 0
    assert p.params.k1 == 2.626 and p.name == "pop-0001"  # what is not sampled is the base's


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"parameters": {"Fmx": {"dist": "normal", "mean": 1.0, "sd": 1.0}}}, "parameters.Fmx`: unknown parameter"),
        ({"parameters": {"Fmax": {"dist": "normal", "mean": 1.0}}}, "`sd` is required for dist = 'normal'"),
        ({"parameters": {"Fmax": {"dist": "uniform", "low": 2.0, "high": 1.0}}}, "`low` must be below high"),
        ({"correlations": {"Fmax,Ta": 1.5}}, "must be in (-1, 1)"),
        ({"correlations": {"Fmax,k1": 0.2}}, "'k1' is not a sampled"),
        ({"participants": ["P1"]}, "degenerate population: leave out base"),
    ],
)
def test_bad_populations_name_the_field(change, expected):
    with pytest.raises(PopulationFileError) as err:
        population_from_dict(_population(**change), "pop.toml")
    assert expected in str(err.value) and "pop.toml" in str(err.value)


# ---------------------------------------------------------------------------------------------- study files
def test_trials_are_the_cross_product_with_stable_keys(tmp_path):
    st = _study(tmp_path, seeds=[0, 1])
    trials = st.trials()
    assert len(trials) == 4 * 1 * 2 * 2
    assert len({t.key for t in trials}) == len(trials)
    assert [t.key for t in _study(tmp_path, seeds=[0, 1]).trials()] == [t.key for t in trials]
    other = _study(tmp_path, seeds=[0, 1], controllers=[{"kind": "nmpc", "iterations": 3}, {"kind": "pid"}])
    changed = {t.key for t in other.trials()} ^ {t.key for t in trials}
    assert len(changed) == 2 * 8  # only the NMPC's trials (8 each side) changed key; the PID's did not


def test_the_example_study_is_valid(tmp_path):
    st = study_from_dict(tomllib.loads(EXAMPLE), "example")
    assert len(st.trials()) == 12 * 1 * 3 and st.tolerances == {"ssrms_max_deg": 2.0}


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"metrics": ["ssrms"]}, "unknown metric 'ssrms'"),
        ({"controller": [{"kind": "pid"}, {"kind": "pid"}]}, "same label"),
        ({"protocols": ["id-pendulum"]}, "identification test"),
        ({"output": {"series_participants": [9]}}, "9 is not a member"),
        ({"population": "missing.toml"}, "does not exist"),
    ],
)
def test_bad_studies_name_the_field(tmp_path, change, expected):
    with pytest.raises(StudyFileError) as err:
        _study(tmp_path, **change)
    assert expected in str(err.value)


# ---------------------------------------------------------------------------------------------- running
@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A real Dask scheduler and two one-thread workers on 127.0.0.1."""
    distributed = pytest.importorskip("distributed")
    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [
        subprocess.Popen(
            dask + ["--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
            env=env,
            cwd=d,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    try:
        end = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < end:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "distributed.cli.dask_worker",
                    address,
                    "--nthreads",
                    "1",
                    "--nworkers",
                    "2",
                    "--no-dashboard",
                    "--host",
                    "127.0.0.1",
                ],
                env=env,
                cwd=d,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=90)
        yield address
    finally:
        # the workers first, each gone before the scheduler is stopped: a worker whose scheduler has already
        # left spends seconds trying to reach it before it exits
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_one_process_two_workers_and_dask_give_identical_rows(tmp_path, dask_cluster):
    st = _study(tmp_path)
    single = run_study(st, tmp_path / "one", workers=1)
    local = run_study(st, tmp_path / "two", workers=2)
    cluster = run_study(st, tmp_path / "dask", scheduler=dask_cluster)
    assert (single.mode, local.mode, cluster.mode) == ("single process", "2 local workers", dask_cluster)
    rows = [_comparable(ResultStore(tmp_path / n).rows()) for n in ("one", "two", "dask")]
    for r in rows:
        for v in r.values():
            for k in ("elapsed_s", "worker", "traceback"):
                v.pop(k, None)
    assert rows[0] == rows[1] == rows[2]
    assert len(rows[0]) == 8 and all(v["status"] == "ok" for v in rows[0].values())
    workers = {r["worker"] for r in ResultStore(tmp_path / "dask").rows()}
    assert len(workers) == 2  # both Dask workers ran trials


def test_a_killed_study_resumes_without_running_a_trial_twice(tmp_path):
    (tmp_path / "short.toml").write_text(SHORT)
    study = {
        "name": "kill",
        "population": _population(size=10),
        "protocols": ["short.toml"],
        "plant": "virtual",
        "controller": [{"kind": "nmpc", "iterations": 2}, {"kind": "pid"}],
    }
    import tomli_w

    (tmp_path / "study.toml").write_text(tomli_w.dumps(study))
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "fesmpc.cli",
        "study",
        str(tmp_path / "study.toml"),
        "--out",
        str(out),
        "--workers",
        "1",
        "--no-progress",
        "--json",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    parts = out / "parts"
    end = time.monotonic() + 120
    while time.monotonic() < end and (not parts.exists() or len(list(parts.glob("*.parquet"))) < 5):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = {r["key"]: r["worker"] for r in ResultStore(out).rows()}
    assert 5 <= len(first) < 20, "the kill should land half-way"
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    summary = json.loads(second.stdout)
    assert summary["total"] == 20 and summary["skipped"] == len(first) and summary["ran"] == 20 - len(first)
    rows = ResultStore(out).rows()
    assert sorted(r["key"] for r in rows) == sorted(t.key for t in load_study(tmp_path / "study.toml").trials())
    for r in rows:  # the trials of the first run kept their rows (same worker): none ran again
        if r["key"] in first:
            assert r["worker"] == first[r["key"]]
    assert not list(parts.glob("*.parquet"))  # compacted


def test_a_study_whose_trials_all_fail_keeps_the_schema(tmp_path):
    import pyarrow.parquet as pq

    pop = _population(size=2, parameters={"Fmax": {"dist": "uniform", "low": 50.0, "high": 60.0}})
    run = run_study(
        _study(tmp_path, population=pop, controllers=[{"kind": "pid"}], model="own"), tmp_path / "o", workers=1
    )
    assert run.failed == 2
    schema = pq.read_schema(tmp_path / "o" / "trials.parquet")
    assert str(schema.field("ssrms_deg").type) == "list<element: double>"
    assert str(schema.field("ssrms_max_deg").type) == "double"


def test_a_trial_that_raises_is_one_failed_row(tmp_path):
    # members too weak to hold 40 deg: their protocol check raises inside the trial
    pop = _population(size=6, seed=2, parameters={"Fmax": {"dist": "uniform", "low": 60.0, "high": 1400.0}})
    st = _study(tmp_path, population=pop, controllers=[{"kind": "pid"}], model="own")
    run = run_study(st, tmp_path / "out", workers=1)
    rows = {r["member"]: r for r in ResultStore(tmp_path / "out").rows()}
    weak = set()
    for m in st.population.sample():  # who cannot hold 40 deg, computed independently of the trials
        try:
            KneeModel(m.participant().params).equilibrium(math.radians(40.0))
        except UnreachableAngleError:
            weak.add(m.name)
    assert weak and len(weak) < 6 and run.failed == len(weak) and run.ran == 6
    import pyarrow.parquet as pq

    schema = pq.read_schema(tmp_path / "out" / "trials.parquet")
    assert str(schema.field("ssrms_deg").type) == "list<element: double>"
    for name, r in rows.items():
        if name in weak:
            assert r["status"] == "failed" and "cannot hold 40" in r["error"] and math.isnan(r["ssrms_max_deg"])
        else:
            assert r["status"] == "ok" and r["error"] == "" and math.isfinite(r["ssrms_max_deg"])


@pytest.mark.parametrize("protocols, plant", [(("regulation", "disturbance"), "virtual"), (("fatigue",), "exact")])
def test_the_chapters_participants_reproduce_reproduce(tmp_path, shared_run, protocols, plant):
    """The degenerate population of P1-P3 gives, trial for trial, the numbers of the trials `fesmpc reproduce`
    runs (its job list: the NMPC, and on the fatigue protocol the PID too, with its isometric tests)."""
    cfg = ReproduceConfig(protocols=protocols, plants=(plant,))
    controllers = sorted({j["controller"] for j in jobs(cfg)})
    st = study_from_dict(
        {
            "name": "chapter",
            "population": {"name": "chapter", "participants": ["P1", "P2", "P3"]},
            "protocols": list(cfg.protocols),
            "plant": plant,
            "model": "own",
            "seeds": [cfg.seed],
            "controller": [{"kind": c, **({"iterations": cfg.iterations} if c == "nmpc" else {})} for c in controllers],
        },
        "chapter",
    )
    run_study(st, tmp_path / "out", workers=2)
    rows = {
        (r["member"], r["protocol"], r["controller"].split("-")[0]): r for r in ResultStore(tmp_path / "out").rows()
    }
    assert len(rows) == len(jobs(cfg))
    for job in jobs(cfg):
        ref = shared_run(
            job["protocol"],
            job["participant"],
            plant=job["plant"],
            controller=job["controller"],
            iterations=cfg.iterations,
            seed=cfg.seed,
        ).metrics
        r = rows[(job["participant"], job["protocol"], job["controller"])]
        assert r["ssrms_deg"] == list(ref.ssrms_deg) and r["transient_rms_deg"] == list(ref.transient_rms_deg)
        assert r["rms_current_mA"] == ref.rms_current_mA
        if ref.ntt_s is not None:  # the fatigue protocol's isometric tests
            assert r["ntt_s"] == ref.ntt_s and r["peak_torque_Nm"] == ref.peak_torque_Nm


def test_the_report_shows_the_fraction_within_tolerance(tmp_path):
    from fesmpc.workflows.study import study as run_and_report

    (tmp_path / "short.toml").write_text(SHORT)
    import tomli_w

    (tmp_path / "s.toml").write_text(
        tomli_w.dumps(
            {
                "name": "rep",
                "population": _population(size=5),
                "protocols": ["short.toml"],
                "plant": "virtual",
                "controller": [{"kind": "pid"}],
                "tolerances": {"ssrms_max_deg": 0.5},
                "output": {"series_participants": [1]},
            }
        )
    )
    o = run_and_report(str(tmp_path / "s.toml"), tmp_path / "out", workers=1, progress=False)
    rows = ResultStore(tmp_path / "out").rows()
    within = 100 * np.mean([r["ssrms_max_deg"] <= 0.5 for r in rows])
    text = Path(o["report_md"]).read_text()
    assert f"| pid | 5 | 0 | {within:.0f} % |" in text
    assert "Spearman rank correlation" in text and "worst participants" in text
    assert (tmp_path / "out" / "figures" / "distributions_short.png").is_file()
    saved = [r["key"] for r in rows if r["participant"] == 1]
    assert (tmp_path / "out" / "series" / saved[0] / "timeseries.csv").is_file()  # the requested time series
    assert not any((tmp_path / "out" / "series" / r["key"]).exists() for r in rows if r["participant"] != 1)


def test_keys_do_not_depend_on_the_folder_the_study_is_read_from(tmp_path, monkeypatch):
    import tomli_w

    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "short.toml").write_text(SHORT)
    (sub / "s.toml").write_text(
        tomli_w.dumps(
            {"name": "k", "population": _population(), "protocols": ["short.toml"], "controller": [{"kind": "pid"}]}
        )
    )
    a = [t.key for t in load_study(sub / "s.toml").trials()]
    monkeypatch.chdir(sub)
    b = [t.key for t in load_study("s.toml").trials()]
    assert a == b
    (sub / "short.toml").write_text(SHORT.replace("8.0", "9.0", 1))  # the protocol changed: so do its keys
    assert not set(a) & {t.key for t in load_study("s.toml").trials()}


def test_a_folder_of_another_study_is_refused(tmp_path):
    run_study(_study(tmp_path, controllers=[{"kind": "pid"}]), tmp_path / "out", workers=1)
    with pytest.raises(InputError, match=r"holds the rows of study"):
        run_study(_study(tmp_path, controllers=[{"kind": "lqr"}]), tmp_path / "out", workers=1)


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"seeds": [0, 0]}, "field `seeds`: lists an entry twice"),
        ({"controller": [{"kind": "pid", "name": "a"}, {"kind": "pid", "name": "b"}]}, "same settings"),
        ({"controller": [{"kind": "pid", "name": "x"}, {"kind": "lqr", "name": "x"}]}, "same label"),
        ({"controller": [{"kind": "pid", "iterations": 3}]}, r"controller.0.iterations`: is an NMPC setting"),
        ({"tolerances": {"ssrms_max_deg": 1.0}, "metrics": ["rms_current_mA"]}, "the metric is not kept"),
        (
            {"tolerances": {"ssrms_max_deg": float("nan")}},
            r"field `tolerances.ssrms_max_deg`: must be a finite number >= 0 \(the metric.s bound\), got nan",
        ),
        ({"tolerances": {"rms_current_mA": -1.0}}, r"field `tolerances.rms_current_mA`: must be a finite number >= 0"),
    ],
)
def test_duplicate_trials_and_meaningless_settings_are_refused(tmp_path, change, expected):
    with pytest.raises(StudyFileError, match=expected):
        _study(tmp_path, **change)


def test_truncation_far_in_a_tail_stays_inside_its_window():
    pop = population_from_dict(
        _population(
            size=200, parameters={"Fmax": {"dist": "normal", "mean": 1000.0, "sd": 10.0, "low": 1080.0, "high": 1090.0}}
        )
    )
    values = np.array([m.values["Fmax"] for m in pop.sample()])
    assert values.min() >= 1080.0 and values.max() <= 1090.0 and np.all(np.isfinite(values))
    assert np.median(values) < 1082.0  # a truncated normal's mass sits at the near end of the window
    with pytest.raises(PopulationFileError, match=r"holds almost none"):
        population_from_dict(
            _population(
                parameters={"Fmax": {"dist": "normal", "mean": 1000.0, "sd": 1.0, "low": 1100.0, "high": 1200.0}}
            )
        )


def test_a_study_runs_the_hybrid_machine_with_the_switching_controller_and_keeps_its_metrics(tmp_path):
    kept = ["ssrms_max_deg", "handovers", "max_handover_dev_deg", "final_fitness", "motor_rms_Nm"]
    st = _study(
        tmp_path,
        population=_population(size=2, parameters={"Fmax": {"dist": "normal", "mean": 1161.4, "sd": 50.0}}),
        protocols=["hybrid"],
        plant="exact",
        model="own",  # each member's controller has its parameters: the exact plant's bounds hold
        controllers=[{"kind": "switching-pid"}, {"kind": "pid"}],
        metrics=kept,
    )
    run_study(st, tmp_path / "out", workers=1)
    rows = ResultStore(tmp_path / "out").rows()
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    by = {(r["controller"], r["participant"]): r for r in rows}
    for member in (0, 1):
        sw, pid = by[("switching-pid", member)], by[("pid", member)]
        assert sw["handovers"] >= 2 and sw["ssrms_max_deg"] < 1.0 and sw["max_handover_dev_deg"] < 0.5
        assert sw["motor_rms_Nm"] > 5.0 and sw["final_fitness"] > pid["final_fitness"]
        assert math.isnan(pid["handovers"]) and pid["motor_rms_Nm"] == 0.0  # the muscle alone, the motor idle
        assert pid["ssrms_max_deg"] > 5.0


def test_a_hybrid_metric_is_a_metric_a_study_may_keep_and_an_unknown_one_is_not(tmp_path):
    with pytest.raises(StudyFileError, match="unknown metric 'motor_power'"):
        _study(tmp_path, metrics=["motor_power"])
    assert _study(tmp_path, metrics=["handovers"]).trials()


def test_a_study_runs_the_hybrid_nmpc_with_its_motor_weight(tmp_path):
    st = _study(
        tmp_path,
        population=_population(size=1, parameters={"Fmax": {"dist": "normal", "mean": 1161.4, "sd": 50.0}}),
        protocols=["hybrid"],
        plant="exact",
        model="own",
        controllers=[
            {"kind": "hybrid-nmpc", "motor_weight": 5.0, "iterations": 2, "step": "bb"},
            {"kind": "hybrid-nmpc", "iterations": 3, "step": "bb"},
        ],
        metrics=["ssrms_max_deg", "motor_rms_Nm", "final_fitness"],
    )
    assert [c.label for c in st.controllers] == ["hybrid-nmpc-2-bb-m5", "hybrid-nmpc-3-bb"]
    assert st.controllers[0].settings == {"kind": "hybrid-nmpc", "iterations": 2, "step": "bb", "motor_weight": 5.0}
    run_study(st, tmp_path / "out", workers=1)
    by = {r["controller"]: r for r in ResultStore(tmp_path / "out").rows()}
    heavy, default = by["hybrid-nmpc-2-bb-m5"], by["hybrid-nmpc-3-bb"]
    assert heavy["ssrms_max_deg"] < 1.0 and default["ssrms_max_deg"] < 1.0
    # the weight reached the trial: a dearer motor works less and the muscle more
    assert heavy["motor_rms_Nm"] < default["motor_rms_Nm"] - 5.0 and heavy["final_fitness"] < default["final_fitness"]


@pytest.mark.parametrize(
    ("controller", "expected"),
    [
        ({"kind": "nmpc", "motor_weight": 1.0}, r"`controller.0.motor_weight`: is no setting of a 'nmpc' controller"),
        ({"kind": "hybrid-nmpc", "terminal": "fixed"}, r"`controller.0.terminal`: is no setting of a 'hybrid-nmpc'"),
        ({"kind": "switching-nmpc", "motor_weight": 1.0}, r"`controller.0.motor_weight`: is no setting of a 'switchi"),
        ({"kind": "hybrid-nmpc", "motor_weight": 0.0}, r"`controller.0.motor_weight`"),
        (
            {"kind": "switching-pid", "iterations": 3},
            r"`controller.0.iterations`: is an NMPC setting; a 'switching-pid'",
        ),
    ],
)
def test_a_hybrid_controllers_settings_are_its_own(tmp_path, controller, expected):
    with pytest.raises(StudyFileError, match=expected):
        _study(tmp_path, controllers=[controller])


def test_a_hung_trial_is_killed_at_its_deadline_and_its_worker_replaced():
    from fesmpc.studies.pool import TimedPool
    from pool_helpers import nap

    pool = TimedPool(nap, 2, timeout_s=1.5)
    payloads = [{"key": "a", "sleep": 0.1}, {"key": "hung", "sleep": 60}, {"key": "b", "sleep": 0.1}]
    payloads += [{"key": "c", "sleep": 0.1}, {"key": "dies", "exit": 3}, {"key": "d", "sleep": 0.1}]
    t0 = time.monotonic()
    outs = {o.payload["key"]: o for o in pool.run(payloads)}
    took = time.monotonic() - t0
    assert set(outs) == {"a", "hung", "b", "c", "dies", "d"}
    assert outs["hung"].problem == "timeout" and "after 1.5 s" in outs["hung"].detail
    assert outs["dies"].problem == "lost" and "exit code 3" in outs["dies"].detail
    assert all(outs[k].row == {"key": k, "pid": outs[k].row["pid"]} for k in "abcd")  # the others all ran
    assert pool.started == 4  # two workers, and one replacement for each of the hung and the dead
    assert took < 30  # not the hung trial's 60 s


def test_a_study_trial_past_its_timeout_is_a_failed_row(tmp_path):
    st = _study(tmp_path, population=_population(size=2), controllers=[{"kind": "pid"}], trial_timeout_s=0.01)
    assert st.trial_timeout_s == 0.01
    run = run_study(st, tmp_path / "out", workers=2)  # a trial (a parsed protocol, 4 s simulated) takes longer
    rows = ResultStore(tmp_path / "out").rows()
    assert run.failed == run.ran == len(rows) == 2 and run.lost == 0
    assert all(
        r["status"] == "failed" and r["error"].startswith("TrialTimeout: still running after 0.01 s") for r in rows
    )
    assert all(math.isnan(r["ssrms_max_deg"]) for r in rows)
    # the timeout is a run setting, not part of a trial's key: the failed rows are stored, as any failed row is
    again = _study(tmp_path, population=_population(size=2), controllers=[{"kind": "pid"}])
    assert [t.key for t in again.trials()] == [t.key for t in st.trials()]
    with pytest.raises(StudyFileError, match=r"field `trial_timeout_s`"):
        _study(tmp_path, trial_timeout_s=0.0)


def test_a_worker_that_dies_right_after_its_row_loses_nothing():
    from fesmpc.studies.pool import TimedPool
    from pool_helpers import reply_then_die

    payloads = [{"key": "a", "die": True}, {"key": "b"}, {"key": "c", "die": True}, {"key": "d"}, {"key": "e"}]
    seen = []
    for out in TimedPool(reply_then_die, 2, timeout_s=30).run(payloads):
        seen.append((out.payload["key"], out.problem))
        time.sleep(0.4)  # a slow consumer: the worker is gone by the time the next payload is given
    assert sorted(seen) == [(k, "") for k in "abcde"]  # every row, none lost, no broken pipe
