"""Robustness campaigns (harness/sweep/campaign.py, harness/sweep/runner.py): expansion, hooks, Dask runs, failures, resume.

The Dask tests share one LocalCluster of two single-threaded worker processes
(what ``python -m harness sweep`` starts by default on this machine) and
drive the CLI against it with ``--scheduler``.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from harness.sweep.campaign import CampaignError, load_campaign
from harness.sweep.runner import Measurement, ResultStore, execute_run, judge, read_results

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    from harness.sweep.runner import local_cluster
    cluster = local_cluster(2)
    client = distributed.Client(cluster)
    yield cluster.scheduler_address, client
    client.close()
    cluster.close()


def _campaign_file(tmp_path, fmus, text: str, name="c.toml") -> Path:
    """The campaign text with [fmus] pointing at this session's FMUs."""
    plant, controller = fmus
    head = f'[fmus]\nplant = "{plant}"\ncontroller = "{controller}"\n\n'
    lines = text.splitlines()
    if "[fmus]" in lines:  # drop the file's own [fmus] table
        i = lines.index("[fmus]")
        j = next(k for k in range(i + 1, len(lines)) if lines[k].startswith("["))
        lines = lines[:i] + lines[j:]
    path = tmp_path / name
    path.write_text(head + "\n".join(lines) + "\n")
    return path


def _sweep(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "harness", "sweep", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def _journal_rows(out: Path) -> list[dict]:
    path = out / "results.jsonl"
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return rows


# ------------------------------------------------------------- no cluster

SMALL = """
[campaign]
seed = 7
samples = 3
[run]
dt = 0.01
t_end = 0.5
[controller]
m0 = 0.16
[[vary]]
names = ["controller.mode", "run.rtol"]
values = [[0, 1e-8], [1, 1e-6]]
[[vary]]
name = "plant.m0"
values = [0.16, 0.18]
[[vary]]
name = "plant.theta"
uniform = [-0.05, 0.05]
"""


def test_expansion_is_seeded_with_common_draws_and_stable_keys(tmp_path, fmus):
    path = _campaign_file(tmp_path, fmus, SMALL)
    runs = load_campaign(path).runs
    assert len(runs) == 2 * 2 * 3
    again = load_campaign(path).runs
    assert [r["key"] for r in runs] == [r["key"] for r in again]
    assert len({r["key"] for r in runs}) == len(runs)
    # draw i is the same robot and the same noise stream at every grid point
    for sample in range(3):
        same = [r for r in runs if r["sample"] == sample]
        assert len({r["settings"]["plant.theta"] for r in same}) == 1
        assert len({r["settings"]["measurement.noise_seed"] for r in same}) == 1
    assert len({r["settings"]["plant.theta"] for r in runs}) == 3
    # names varied together stay together; the controller keeps its own m0
    assert {(r["settings"]["controller.mode"], r["settings"]["run.rtol"]) for r in runs} == {(0, 1e-8), (1, 1e-6)}
    assert all(r["settings"]["controller.m0"] == 0.16 for r in runs)
    assert {r["controller"] for r in runs} == {"NSLQC", "NMPC"}
    # FMUs varied as pairs (e.g. built for another passive joint index): the label names them
    pairs = SMALL + ('[[vary]]\nnames = ["fmus.plant", "fmus.controller"]\n'
                     'values = [["k5/P.fmu", "k5/C.fmu"], ["k4/P.fmu", "k4/C.fmu"]]\n')
    labels = {r["controller"] for r in load_campaign(_campaign_file(tmp_path, fmus, pairs, "p.toml")).runs}
    assert labels == {"k5/C NSLQC", "k5/C NMPC", "k4/C NSLQC", "k4/C NMPC"}
    # another seed draws other values
    other = _campaign_file(tmp_path, fmus, SMALL.replace("seed = 7", "seed = 8"), "d.toml")
    assert load_campaign(other).runs[0]["settings"]["plant.theta"] != runs[0]["settings"]["plant.theta"]


@pytest.mark.parametrize("text, match", [
    ("[[vary]]\nname = \"plant.m0\"\n", "exactly one of values"),
    ("[[vary]]\nname = \"m0\"\nvalues = [1]\n", "NAMESPACE.NAME"),
    ("[noise]\nomega = 0.1\n", "channels are"),
    ("[noise]\ntheta = -0.1\n", "standard deviation"),
    ("[measurement]\ndelay_steps = 1.5\n", "whole number"),
    ("[[vary]]\nname = \"plant.m0\"\nuniform = [0.2, 0.1]\n", "low < high"),
    ("[criteria]\nmax_theta = 0.1\n", "unknown criterion"),
    ("[[vary]]\nnames = [\"plant.m0\", \"plant.l0\"]\nvalues = [[0.1]]\n", "list 2 items"),
    ("[plant\n", "not valid TOML"),
])
def test_bad_campaign_files_say_what_is_wrong(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CampaignError, match=match):
        load_campaign(path)


def test_cli_bad_campaign_is_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[run]\ndt = \"fast\"\n")
    proc = _sweep(path, "--out", tmp_path / "o")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: campaign bad.toml: run.dt must be a finite number, got 'fast'"]


def test_measurement_adds_seeded_noise_per_channel_and_delays_by_whole_steps():
    far = time.perf_counter() + 100
    m = Measurement([0.0, 0.0, 0.0, 0.0], 2, seed=1, deadline=far)
    seen = [m(n, 0.01 * n, [float(n), 0.0, 0.0, 0.0])[0] for n in range(6)]
    assert seen == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]  # the first sample held, then two steps late
    std = [0.01, 0.0, 0.2, 0.0]
    a = Measurement(std, 0, seed=5, deadline=far)
    xs = np.array([a(n, 0.0, [1.0, 2.0, 3.0, 4.0]) for n in range(4000)])
    assert np.allclose(xs[:, [1, 3]], [2.0, 4.0])                              # noiseless channels untouched
    assert np.allclose(xs.std(axis=0)[[0, 2]], [0.01, 0.2], rtol=0.05)
    assert np.allclose(xs.mean(axis=0), [1, 2, 3, 4], atol=0.02)
    first = Measurement(std, 0, seed=5, deadline=far)(0, 0.0, [1.0, 2.0, 3.0, 4.0])
    assert first == xs[0].tolist()                                             # same seed, same noise
    with pytest.raises(Exception, match="stopped at t = 0.3"):
        Measurement(std, 0, seed=5, deadline=time.perf_counter() - 1)(3, 0.3, [0.0] * 4)


def test_judge_applies_each_criterion():
    row = {"status": "ok", "max_abs_theta": 0.12, "min_head_z": 0.05, "fallbacks": 0}
    assert judge(row, {"max_abs_theta": 0.15, "min_head_z": 0.0, "no_fallback": True}) == []
    assert judge(row, {"max_abs_theta": 0.1}) == ["max_abs_theta"]
    assert judge(row, {"min_head_z": 0.06}) == ["min_head_z"]
    assert judge(dict(row, fallbacks=2), {"no_fallback": True}) == ["no_fallback"]
    assert judge(dict(row, fallbacks=2), {"no_fallback": False}) == []
    assert judge(dict(row, max_abs_theta=float("nan")), {"max_abs_theta": 1.0}) == ["max_abs_theta"]
    assert judge(dict(row, status="timeout"), {}) == ["timeout"]


def test_result_store_keeps_rows_through_a_torn_last_line(tmp_path):
    store = ResultStore(tmp_path)
    for i in range(3):
        store.add({"index": i, "key": f"k{i}", "status": "ok", "max_abs_theta": 0.1 * i, "_trace": None})
    store.close()
    with open(tmp_path / "results.jsonl", "a") as fh:
        fh.write('{"index": 3, "key": "k3", "sta')  # a kill in the middle of a write
    again = ResultStore(tmp_path)
    again.load()
    assert sorted(again.rows) == ["k0", "k1", "k2"]
    assert [r["key"] for r in read_results(tmp_path / "results.parquet")] == ["k0", "k1", "k2"]
    # a quantity whose values mix text and numbers is stored as text
    from harness.sweep.runner import write_results
    write_results(tmp_path / "mixed.parquet", [{"index": 0, "q": "a"}, {"index": 1, "q": 2}, {"index": 2, "q": None}])
    assert [r["q"] for r in read_results(tmp_path / "mixed.parquet")] == ["a", "2", None]


def test_a_run_applies_plant_and_controller_parameters_separately(tmp_path, fmus):
    """Model mismatch: w_c given to the plant only, to the controller only, and to both differ."""
    text = SMALL.replace("samples = 3", "samples = 1")
    runs = load_campaign(_campaign_file(tmp_path, fmus, text)).runs
    base = dict(runs[0], settings=dict(runs[0]["settings"], **{"plant.m0": 0.16}))
    results = {}
    for where in ("plant", "controller", "robot"):
        run = dict(base, settings=dict(base["settings"], **{f"{where}.w_c": 0.23}))
        row = execute_run(run, {})
        assert row["status"] == "ok", row["reason"]
        results[where] = row["max_abs_theta"]
    nominal = execute_run(base, {})["max_abs_theta"]
    values = [nominal, *results.values()]
    assert len({round(v, 12) for v in values}) == 4, values


# ------------------------------------------------------------- on Dask

def test_ci_campaign_of_200_runs(tmp_path, fmus, cluster):
    address, client = cluster
    path = _campaign_file(tmp_path, fmus, (ROOT / "examples" / "ci.toml").read_text())
    campaign = load_campaign(path)
    assert len(campaign.runs) == 200
    out = tmp_path / "out"
    proc = _sweep(path, "--out", out, "--scheduler", address)
    assert proc.returncode == 0, proc.stderr
    rows = read_results(out / "results.parquet")
    assert len(rows) == 200 and len({r["key"] for r in rows}) == 200
    assert [r["index"] for r in rows] == list(range(200))
    assert all(r["status"] == "ok" for r in rows), {r["reason"] for r in rows}
    for r in rows:  # pass = the criteria on the recorded metrics
        assert r["passed"] == (r["max_abs_theta"] <= 0.1 and r["min_head_z"] >= 0.0 and r["fallbacks"] == 0)
        assert r["fallbacks_source"] in ("log", "output")
        assert r["wall_s"] > 0 and r["cpu_s"] > 0
    # the inputs are the campaign's draws; both controllers met the same draws
    by_key = {r["key"]: r for r in campaign.runs}
    assert all(r["plant.theta"] == by_key[r["key"]]["settings"]["plant.theta"] for r in rows)
    # FMUs loaded once per worker process, not per run
    per_pid = {}
    for r in rows:
        per_pid.setdefault(r["pid"], []).append(r)
    assert len(per_pid) >= 2
    assert all(max(r["fmu_loads_in_process"] for r in g) == 2 for g in per_pid.values())
    assert max(r["runs_in_process"] for r in rows) >= 50
    # both outcomes occur, and the summary counts them
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 200 and summary["passed"] == sum(r["passed"] for r in rows)
    assert 0 < summary["passed"] < 200
    for label, s in summary["per_controller"].items():
        group = [r for r in rows if r["controller"] == label]
        assert s["passed"] == sum(r["passed"] for r in group)
        assert s["max_abs_theta_max"] == max(r["max_abs_theta"] for r in group)
    assert {g["value"] for g in summary["per_quantity"]["plant.friction"]} == {"0", "0.01"}
    assert "pass" in proc.stdout and "NMPC" in proc.stdout
    figures = {Path(f).name for f in summary["figures"]}
    assert {"max_theta_by_controller.png", "worst_theta.png",
            "passmap_controller.mode__plant.friction.png"} <= figures
    assert all((out / "figures" / f).stat().st_size > 5000 for f in figures)
    worst = json.loads((out / "worst_traces.json").read_text())
    assert worst[0]["max_abs_theta"] == max(r["max_abs_theta"] for r in rows)
    # a row is the run: redone here, in this process, it gives the same figures
    first = next(r for r in campaign.runs if r["key"] == rows[17]["key"])
    again = execute_run(first, campaign.criteria)
    assert again["max_abs_theta"] == pytest.approx(rows[17]["max_abs_theta"], rel=1e-9)


FAULTS = """
[campaign]
seed = 3
[run]
dt = 0.01
t_end = 1.0
rtol = 1e-8
timeout_s = 120
[criteria]
max_abs_theta = 0.5
[[vary]]
names = ["debug.fault", "controller.s_h_start", "plant.friction", "run.timeout_s"]
values = [["hang-hard", 0.35, 0.0, 3], ["", 0.35, 0.0, 120], ["raise", 0.35, 0.0, 120], ["crash", 0.35, 0.0, 120],
          ["hang", 0.35, 0.0, 3], ["", 0.2, 0.0, 120], ["", 0.35, -0.1, 120], ["", 0.36, 0.0, 120]]
"""


def test_failed_runs_are_recorded_with_their_reason_and_the_campaign_goes_on(tmp_path, fmus, cluster):
    address, client = cluster
    path = _campaign_file(tmp_path, fmus, FAULTS)
    out = tmp_path / "out"
    proc = _sweep(path, "--out", out, "--scheduler", address, "--format", "csv", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    rows = {(r["debug.fault"] or "", r["controller.s_h_start"], r["plant.friction"]): r
            for r in read_results(out / "results.csv")}
    assert len(rows) == 8
    assert rows[("", 0.35, 0.0)]["status"] == "ok" and rows[("", 0.36, 0.0)]["status"] == "ok"
    raised = rows[("raise", 0.35, 0.0)]
    assert raised["status"] == "error" and "RuntimeError: debug.fault = raise" in raised["reason"]
    # FMU errors: each FMU rejects a bad value with its own reason
    rejected = rows[("", 0.2, 0.0)]["reason"]
    assert rows[("", 0.2, 0.0)]["status"] == "error"
    assert "controller FMU" in rejected and "s_h_start must be inside the valid interval" in rejected
    rejected = rows[("", 0.35, -0.1)]["reason"]
    assert rows[("", 0.35, -0.1)]["status"] == "error"
    assert "plant FMU" in rejected and "friction must be >= 0" in rejected
    hung = rows[("hang", 0.35, 0.0)]  # between steps: stopped at the next one
    assert hung["status"] == "timeout" and "over run.timeout_s = 3 s" in hung["reason"]
    stuck = rows[("hang-hard", 0.35, 0.0)]  # inside a step: the watchdog ends the worker process
    assert stuck["status"] == "timeout" and "stuck inside an FMU call" in stuck["reason"], stuck["reason"]
    assert "ended after 5 s, 2 times" in stuck["reason"]
    crashed = rows[("crash", 0.35, 0.0)]
    assert crashed["status"] == "crashed" and "worker process died" in crashed["reason"]
    assert not any(r["passed"] for r in rows.values() if r["status"] != "ok")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == {"ok": 2, "error": 3, "timeout": 2, "crashed": 1}


def test_interrupt_loses_no_run_and_resume_runs_the_rest_through_a_killed_worker(tmp_path, fmus, cluster):
    address, client = cluster
    text = (ROOT / "examples" / "ci.toml").read_text()
    path = _campaign_file(tmp_path, fmus, text)
    out = tmp_path / "out"
    args = [sys.executable, "-m", "harness", "sweep", path, "--out", out, "--scheduler", address,
            "--limit", "60", "--no-figures"]
    proc = subprocess.Popen(list(map(str, args)), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while len(_journal_rows(out)) < 8 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "use --resume" in stderr
    first = {r["key"]: r for r in _journal_rows(out)}
    assert 8 <= len(first) < 60
    table = {r["key"] for r in read_results(out / "results.parquet")}
    assert table == set(first)  # the table was written on the way out

    again = _sweep(path, "--out", out, "--scheduler", address, "--limit", "60", "--no-figures")
    assert again.returncode == 2 and "pass --resume" in again.stderr

    # resume, and kill a worker process while it runs
    pids_before = set(client.run(os.getpid).values())
    proc = subprocess.Popen(list(map(str, args + ["--resume"])), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    while len(_journal_rows(out)) < len(first) + 5 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    victim = sorted(pids_before)[0]
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=180)
    assert proc.returncode == 0, stderr
    assert f"{len(first)} already in results.parquet, {60 - len(first)} to run" in stderr
    rows = read_results(out / "results.parquet")
    assert sorted(r["index"] for r in rows) == list(range(60))
    assert all(r["status"] == "ok" for r in rows), [r["reason"] for r in rows if r["status"] != "ok"]
    by_key = {r["key"]: r for r in rows}
    assert all(by_key[k]["wall_s"] == first[k]["wall_s"] for k in first)  # not run again
    pids = {r["pid"] for r in rows if r["key"] not in first}
    assert pids - pids_before, "no run on a replacement worker"
    assert len(client.run(os.getpid)) == 2  # the dead worker was replaced


def test_resume_with_retry_failed_runs_only_the_failed_again(tmp_path, fmus, cluster):
    address, client = cluster
    text = """
[run]
dt = 0.01
t_end = 0.3
[[vary]]
name = "plant.friction"
values = [0.0, -0.1]
"""
    path = _campaign_file(tmp_path, fmus, text)
    out = tmp_path / "out"
    assert _sweep(path, "--out", out, "--scheduler", address, "--no-figures").returncode == 0
    before = {r["plant.friction"]: r for r in read_results(out / "results.parquet")}
    assert before[-0.1]["status"] == "error" and before[0.0]["status"] == "ok"
    proc = _sweep(path, "--out", out, "--scheduler", address, "--no-figures", "--resume", "--retry-failed")
    assert proc.returncode == 0, proc.stderr
    assert "1 already in results.parquet, 1 to run" in proc.stderr
    after = {r["plant.friction"]: r for r in read_results(out / "results.parquet")}
    assert len(after) == 2
    assert after[0.0]["wall_s"] == before[0.0]["wall_s"]        # kept
    assert after[-0.1]["wall_s"] != before[-0.1]["wall_s"]      # run again (and fails again)
    assert after[-0.1]["status"] == "error"
