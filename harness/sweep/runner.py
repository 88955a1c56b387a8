"""Robustness campaigns on Dask: ``python -m harness sweep CAMPAIGN --out DIR``.

Each run of a campaign (harness/sweep/campaign.py) is one Dask task running
``execute_run`` in a worker process: one closed loop of harness.master.cosim with the
run's plant and controller parameters, measurement noise and delay.  The
client collects the rows as the tasks finish.

Workers: one thread each (pythonfmu runs the controller in the worker's own
Python, one controller module per process, and the loop holds the GIL), a
LocalCluster of one worker per core by default, or any running Dask cluster
(``--scheduler ADDRESS``) whose workers can import this project and read the
FMU paths.  A worker process extracts and loads each FMU once
(``_loaded_fmu``, a per-process cache) and instantiates it per run.

Failures: an FMU error or any exception in a run becomes a row with status
"error" and the reason; a run over ``run.timeout_s`` is stopped at its next
step (status "timeout"); a run whose worker process dies (a crash in an FMU
binary, the kernel's OOM killer, a kill) is retried once on a fresh worker
(the nanny replaces the dead one; a node failure on a cluster is not the run's
fault) and recorded as "crashed" when it dies again.  The campaign goes on in
every case.

Results: every finished run is appended at once to DIR/results.jsonl (flushed
per row: a killed client loses no finished run) and DIR/results.parquet (or
.csv) is rewritten from it atomically every few seconds and at the end.
``--resume`` skips the runs whose key (a hash of all their settings) is there.
"""
from __future__ import annotations

import atexit
import ctypes
import json
import logging
import math
import os
import re
import shutil
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from harness.sweep.campaign import CHANNELS, CRITERIA, Campaign, run_config_parts

TRACE_POINTS = 300          # theta trace kept per run for the worst-runs figure
WORST_KEPT = 6              # worst runs whose traces are kept
FLUSH_SECONDS = 2.0         # the table file is rewritten at most this often
CRASH_RETRIES = 1           # a run whose worker died is tried this many more times


# ---------------------------------------------------------------- worker side

class RunTimeout(Exception):
    """The run exceeded run.timeout_s of wall-clock time."""


HARD_TIMEOUT_TOPIC = "sweep-hard-timeout"
_WATCHDOG = {"key": None, "deadline": None, "thread": None, "worker": None}


def hard_timeout_s(timeout: float) -> float:
    """When a run stuck inside one FMU call (never reaching the per-step check) is ended."""
    return timeout + max(2.0, 0.5 * timeout)


def _arm_watchdog(key: str, seconds: float) -> None:
    """End this process if the run is still going after ``seconds``.

    The per-step check (Measurement) cannot stop a run stuck inside an FMU's
    C code.  The kernel's SIGALRM, at its default action, ends the process
    even while a C call holds the GIL; a thread first tells the scheduler why
    (best effort), so the run is recorded as a timeout, not a crash.
    """
    from distributed import get_worker
    # get_worker() works only in a task's thread: the watchdog thread keeps it
    _WATCHDOG.update(key=key, deadline=time.monotonic() + seconds, worker=get_worker())
    if _WATCHDOG["thread"] is None:
        _WATCHDOG["thread"] = threading.Thread(target=_watch, name="sweep-watchdog", daemon=True)
        _WATCHDOG["thread"].start()
    signal.setitimer(signal.ITIMER_REAL, seconds + 1.0)


def _disarm_watchdog() -> None:
    signal.setitimer(signal.ITIMER_REAL, 0)
    _WATCHDOG.update(key=None, deadline=None)


def _watch() -> None:
    told = None
    while True:
        time.sleep(0.2)
        key, deadline = _WATCHDOG["key"], _WATCHDOG["deadline"]
        if key is not None and key != told and deadline is not None and time.monotonic() > deadline:
            told = key
            try:
                _WATCHDOG["worker"].log_event(HARD_TIMEOUT_TOPIC, {"key": key, "pid": os.getpid()})
            except Exception:
                pass


_FMU_CACHE: dict = {}
_PROCESS = {"fmu_loads": 0, "runs": 0}


def _cleanup_extracted() -> None:
    for loaded in _FMU_CACHE.values():
        shutil.rmtree(loaded["folder"], ignore_errors=True)


atexit.register(_cleanup_extracted)


def _loaded_fmu(path: str, role: str):
    """(FmuInterface, extraction folder) of an FMU, read, extracted and loaded once per process.

    Holding a ctypes handle keeps the binary loaded between runs: fmpy's
    freeInstance unloads the library, and a fresh extraction per run would load
    a new copy of pythonfmu's library each time (memory that never comes back).
    """
    from fmpy import extract
    from harness.master.fmu_instance import shared_library
    from harness.master.interface import read_fmu

    stat = os.stat(path)
    key = (path, role, stat.st_mtime_ns, stat.st_size)
    hit = _FMU_CACHE.get(key)
    if hit is None:
        fmu = read_fmu(path, role)
        folder = extract(path)
        handles = []
        for interface in (fmu.description.modelExchange, fmu.description.coSimulation):
            if interface is not None:
                binary = shared_library(folder, fmu.description, interface.modelIdentifier)
                if binary.is_file() and not any(h._name == str(binary) for h in handles):
                    handles.append(ctypes.CDLL(str(binary)))
        hit = _FMU_CACHE[key] = {"fmu": fmu, "folder": folder, "handles": handles}
        _PROCESS["fmu_loads"] += 1
    return hit["fmu"], hit["folder"]


class Measurement:
    """What the controller reads: the plant's state plus seeded Gaussian noise, delayed by whole steps.

    Before ``delay_steps`` samples exist the controller keeps reading the
    first one (the sensor's first value held).  Also the run's watchdog: it is
    called at every step, so it stops a run over its wall-clock budget.
    """

    def __init__(self, noise_std, delay_steps: int, seed: int, deadline: float, fault: str = "",
                 n_steps: int = 0):
        self.std = np.asarray(noise_std, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.samples = deque(maxlen=int(delay_steps) + 1)
        self.deadline = deadline
        self.fault = fault
        # mid-run; a hang inside a step from the first one (a slow start on a
        # loaded machine must not reach the per-step timeout before it)
        self.fault_step = 0 if fault == "hang-hard" else n_steps // 2

    def __call__(self, n: int, t: float, values):
        if self.fault and n == self.fault_step:
            self._inject()
        if time.perf_counter() > self.deadline:
            raise RunTimeout(f"stopped at t = {t:.6g} s")
        x = np.array(values, dtype=float)
        if self.std.any():
            x[:len(self.std)] += self.std * self.rng.standard_normal(len(self.std))
        self.samples.append(x)
        return self.samples[0].tolist()

    def _inject(self) -> None:
        if self.fault == "crash":  # as a segfault in an FMU binary would: no Python cleanup
            os.kill(os.getpid(), signal.SIGKILL)
        if self.fault == "hang":
            while time.perf_counter() <= self.deadline:
                time.sleep(0.01)
        if self.fault == "hang-hard":  # as a loop inside an FMU's C code: the step never returns
            while True:
                time.sleep(0.01)


def _fallbacks_from_log(log: list[str]) -> int:
    """NMPC fallbacks the pythonfmu controller logged ("... (event N)": the first 10, then every 1000th)."""
    events = [int(m.group(1)) for m in (re.search(r"NMPC solution not used.*\(event (\d+)\)", line)
                                        for line in log) if m]
    return max(events, default=0)


def judge(row: dict, criteria: dict) -> list[str]:
    """The pass criteria a finished run misses (empty: it passes)."""
    missed = []
    if row["status"] != "ok":
        return [row["status"]]
    if "max_abs_theta" in criteria and not row["max_abs_theta"] <= criteria["max_abs_theta"]:
        missed.append("max_abs_theta")
    if "min_head_z" in criteria and not row["min_head_z"] >= criteria["min_head_z"]:
        missed.append("min_head_z")
    if criteria.get("no_fallback") and row["fallbacks"] > 0:
        missed.append("no_fallback")
    return missed


METRIC_COLUMNS = ("max_abs_theta", "rms_theta", "min_head_z", "max_abs_psi0_error", "max_abs_u",
                  "fallbacks", "controller_cpu_s")


def _base_row(run: dict) -> dict:
    row = {"index": run["index"], "key": run["key"], "sample": run["sample"], "controller": run["controller"],
           "status": "", "passed": False, "missed": "", "reason": ""}
    row.update({name: value for name, value in run["settings"].items()})
    row.update(dict.fromkeys(METRIC_COLUMNS, math.nan))
    row.update({"fallbacks_source": "", "wall_s": math.nan, "cpu_s": math.nan, "pid": os.getpid(),
                "worker": "", "rss_mb": math.nan, "runs_in_process": 0, "fmu_loads_in_process": 0})
    return row


def execute_run(run: dict, criteria: dict) -> dict:
    """One closed loop of a campaign, as a results row (never raises: failures are rows)."""
    from harness.master.cosim import CosimError, RunConfig, run_cosimulation
    from harness.master.interface import InterfaceError
    from harness.master.results import metrics

    wall0, cpu0 = time.perf_counter(), time.thread_time()
    settings = run["settings"]
    row = _base_row(run)
    trace = None
    timeout = float(settings["run.timeout_s"])
    in_worker = bool(_worker_address())
    if in_worker and threading.current_thread() is not threading.main_thread():
        _arm_watchdog(run["key"], hard_timeout_s(timeout))
    try:
        parts = run_config_parts(settings)
        fault = settings.get("debug.fault", "")
        if fault == "raise":
            raise RuntimeError("debug.fault = raise: an exception inside the run")
        plant, plant_dir = _loaded_fmu(settings["fmus.plant"], "plant")
        controller, ctrl_dir = _loaded_fmu(settings["fmus.controller"], "controller")
        run_opts = dict(parts["run"])
        run_opts.pop("timeout_s")
        dt, t_end = float(run_opts["dt"]), float(run_opts["t_end"])
        measure = Measurement([parts["noise"][c] for c in CHANNELS], int(settings["measurement.delay_steps"]),
                              int(settings["measurement.noise_seed"]), wall0 + timeout, fault,
                              n_steps=int(math.ceil(t_end / dt - 1e-9)))
        config = RunConfig(**run_opts, params=parts["robot"], plant_params=parts["plant"],
                           controller_params=parts["controller"], measure=measure, progress=False,
                           extracted={settings["fmus.plant"]: plant_dir, settings["fmus.controller"]: ctrl_dir},
                           label=f"run {run['index']}")
        result = run_cosimulation(plant, controller, config)
        m = metrics(result.data)
        row.update(max_abs_theta=m["max_abs_theta_rad"], rms_theta=m["rms_theta_rad"],
                   max_abs_psi0_error=m["max_abs_psi0_error_rad"], max_abs_u=m["max_abs_u_rad_s2"],
                   controller_cpu_s=m["controller_cpu_s"],
                   min_head_z=(float(np.min(result.data["head_z"])) if "head_z" in result.data.dtype.names
                               else math.nan))
        if result.fallbacks is not None:
            row.update(fallbacks=result.fallbacks, fallbacks_source="output")
        else:
            row.update(fallbacks=_fallbacks_from_log(result.log), fallbacks_source="log")
        pick = np.unique(np.linspace(0, len(result.data) - 1, min(TRACE_POINTS, len(result.data))).astype(int))
        trace = {"time": result.data["time"][pick].tolist(), "theta": result.data["theta"][pick].tolist()}
        row["status"] = "ok"
    except RunTimeout as exc:
        row.update(status="timeout", reason=f"over run.timeout_s = {timeout:g} s of wall time: {exc}")
    except (CosimError, InterfaceError) as exc:
        row.update(status="error", reason=str(exc))
    except Exception as exc:  # anything else in a run must not stop the campaign
        row.update(status="error", reason=f"{type(exc).__name__}: {exc}")
    finally:
        if in_worker:
            _disarm_watchdog()
    _PROCESS["runs"] += 1
    row.update(wall_s=time.perf_counter() - wall0, cpu_s=time.thread_time() - cpu0,
               runs_in_process=_PROCESS["runs"], fmu_loads_in_process=_PROCESS["fmu_loads"],
               rss_mb=_rss_mb(), worker=_worker_address())
    missed = judge(row, criteria)
    row.update(passed=not missed, missed=";".join(missed))
    row["_trace"] = trace
    return row


def _rss_mb() -> float:
    try:
        import psutil
        return psutil.Process().memory_info().rss / 2**20
    except Exception:
        return math.nan


def _worker_address() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except Exception:
        return ""


def crashed_row(run: dict, criteria: dict, reason: str) -> dict:
    row = _base_row(run)
    row.update(status="crashed", reason=reason, pid=-1)
    missed = judge(row, criteria)
    row.update(passed=False, missed=";".join(missed))
    return row


# ---------------------------------------------------------------- results

class ResultStore:
    """results.jsonl (append per row: the record that survives a kill) and results.parquet/.csv (a view)."""

    def __init__(self, out: Path, fmt: str = "parquet"):
        if fmt not in ("parquet", "csv"):
            raise ValueError(f"results format must be parquet or csv, got {fmt!r}")
        self.out = out
        self.fmt = fmt
        self.journal = out / "results.jsonl"
        self.table = out / f"results.{fmt}"
        self.rows: dict[str, dict] = {}
        self.worst_path = out / "worst_traces.json"
        self.worst: list[dict] = []
        self._last_flush = 0.0
        self._dirty = False
        self._fh = None

    def exists(self) -> bool:
        return self.journal.exists() or self.table.exists()

    def load(self) -> None:
        """Rows already recorded (the journal; a torn last line from a kill is skipped)."""
        if self.journal.exists():
            with open(self.journal) as fh:
                for line in fh:
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    self.rows[row["key"]] = row  # a re-run (--retry-failed) replaces the old row
        elif self.table.exists():
            for row in read_results(self.table):
                self.rows[row["key"]] = row
        if self.worst_path.exists():
            self.worst = json.loads(self.worst_path.read_text())

    def add(self, row: dict) -> None:
        trace = row.pop("_trace", None)
        if self._fh is None:
            self._fh = open(self.journal, "a")
        self._fh.write(json.dumps(row, default=_json_default) + "\n")
        self._fh.flush()
        self.rows[row["key"]] = row
        self._dirty = True
        if trace is not None and row["status"] == "ok":
            self.worst.append({"key": row["key"], "index": row["index"], "controller": row["controller"],
                               "max_abs_theta": row["max_abs_theta"], "passed": row["passed"], **trace})
            self.worst.sort(key=lambda w: -w["max_abs_theta"])
            del self.worst[WORST_KEPT:]

    def flush(self, force: bool = False) -> None:
        if not self._dirty or (not force and time.monotonic() - self._last_flush < FLUSH_SECONDS):
            return
        write_results(self.table, list(self.rows.values()))
        _atomic_write_text(self.worst_path, json.dumps(self.worst))
        self._last_flush = time.monotonic()
        self._dirty = False

    def close(self) -> None:
        self.flush(force=True)
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_results(path: Path, rows: list[dict]) -> None:
    """The table, rows in campaign order, written to a temporary file and renamed (never half-written)."""
    import pyarrow as pa
    rows = sorted(rows, key=lambda r: r["index"])
    columns = list(dict.fromkeys(k for r in rows for k in r))
    records = [{c: r.get(c) for c in columns} for r in rows]
    for c in columns:  # a column of text and numbers (e.g. a choice of both) is stored as text
        kinds = {isinstance(r[c], str) for r in records if r[c] is not None}
        if len(kinds) > 1:
            for r in records:
                r[c] = None if r[c] is None else str(r[c])
    table = pa.Table.from_pylist(records)
    tmp = path.with_name(path.name + ".tmp")
    if path.suffix == ".csv":
        import pyarrow.csv as pcsv
        pcsv.write_csv(table, tmp)
    else:
        import pyarrow.parquet as pq
        pq.write_table(table, tmp)
    os.replace(tmp, path)


def read_results(path) -> list[dict]:
    path = Path(path)
    if path.suffix == ".csv":
        import pyarrow.csv as pcsv
        table = pcsv.read_csv(path)
    else:
        import pyarrow.parquet as pq
        table = pq.read_table(path)
    return table.to_pylist()


# ---------------------------------------------------------------- client side

class _Progress:
    """tqdm bar (done, failed, ETA) on a terminal; a plain line every 10 % otherwise."""

    def __init__(self, total: int, enabled: bool | None, log):
        from tqdm import tqdm
        self.total, self.done, self.failed, self.log = total, 0, 0, log
        self.start = time.monotonic()
        tty = sys.stderr.isatty() if enabled is None else enabled
        size = {"dynamic_ncols": True}
        try:  # a terminal that reports no size (a fresh pty) would get no bar from tqdm
            if 0 in os.get_terminal_size(sys.stderr.fileno()):
                size = {"ncols": 80, "nrows": 24}
        except OSError:
            size = {"ncols": 80, "nrows": 24}
        self.bar = tqdm(total=total, unit="run", desc="sweep", file=sys.stderr, **size) if tty else None
        self.next_line = 0.1

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] != "ok"
        if self.bar is not None:
            self.bar.set_postfix_str(f"failed {self.failed}", refresh=False)
            self.bar.update(1)
        elif self.total and self.done / self.total >= self.next_line - 1e-9:
            elapsed = time.monotonic() - self.start
            eta = elapsed / self.done * (self.total - self.done)
            self.log(f"sweep: {self.done}/{self.total} runs done, {self.failed} failed, "
                     f"{60 * self.done / max(elapsed, 1e-9):.1f} runs/min, ETA {eta:.0f} s")
            self.next_line = math.floor(self.done / self.total * 10 + 1) / 10

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def local_cluster(workers: int | None = None):
    """A LocalCluster of single-threaded worker processes (default: one per core).

    The scheduler hands each worker one run at a time (worker-saturation 1.0,
    instead of a small queue on the worker): when a worker dies, only the run
    it was executing counts the death against its retries.
    """
    import dask
    from distributed import LocalCluster
    # LocalCluster closes a worker's nanny when no worker of that name is back
    # lost-worker-timeout after a removal (15 s): a timer left by one dead
    # worker would then fire in the gap of its next death and lose the slot for
    # good.  Our workers are always restarted by their nanny.  (Read when a
    # worker goes, so set for the process, not only while creating the cluster.)
    dask.config.set({"distributed.deploy.lost-worker-timeout": "7 days"})
    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
        return LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                            dashboard_address=":0", silence_logs=logging.CRITICAL,
                            scheduler_kwargs={"allowed_failures": CRASH_RETRIES})


def start_client(workers: int | None = None, scheduler: str | None = None):
    """(client, cluster or None): our LocalCluster, or a client of a running cluster at ``scheduler``."""
    from distributed import Client
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise ValueError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    cluster = local_cluster(workers)
    return Client(cluster), cluster


def collect(client, runs: list[dict], criteria: dict, on_row, key_prefix: str = "sweep") -> None:
    """Submit every run as a task and give each finished row to ``on_row`` as it arrives.

    A run whose worker died (twice) becomes a "crashed" row, or a "timeout"
    row when the watchdog ended it.
    """
    from distributed import as_completed

    def hard_timeouts() -> set:
        try:
            return {msg.get("key") for _, msg in client.get_events(HARD_TIMEOUT_TOPIC)}
        except Exception:
            return set()

    token = f"{os.getpid()}-{time.time_ns() % 10**9}"
    futures = {client.submit(execute_run, r, criteria, key=f"{key_prefix}-{r['key']}-{token}", pure=False,
                             priority=-r["index"]): r for r in runs}
    for future in as_completed(futures):
        r = futures.pop(future)
        try:
            row = future.result()
        except Exception as exc:  # the task itself never raises: its worker died
            name = type(exc).__name__
            reason = (f"the worker process died running it, {CRASH_RETRIES + 1} times "
                      f"(crash in an FMU binary, out of memory or killed)" if name == "KilledWorker"
                      else f"{name}: {exc}")
            row = crashed_row(r, criteria, reason)
            if r["key"] in hard_timeouts():
                limit = float(r["settings"]["run.timeout_s"])
                row.update(status="timeout", missed="timeout",
                           reason=f"stuck inside an FMU call past run.timeout_s = {limit:g} s: its worker process "
                                  f"was ended after {hard_timeout_s(limit):g} s, {CRASH_RETRIES + 1} times")
        future.release()
        on_row(row)


def _quiet_distributed() -> None:
    # A worker killed mid-run is expected here and recorded in the results;
    # distributed's warnings about it would only break the progress bar.
    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.client",
                 "distributed.worker", "distributed.core", "distributed.comm"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def run_campaign(campaign: Campaign, out, *, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, limit: int | None = None, fmt: str = "parquet",
                 retry_failed: bool = False, progress: bool | None = None, figures: bool = True,
                 client=None, log=print) -> dict:
    """Run the campaign's pending runs on Dask, record every row, then summarise (see module docstring)."""
    out = Path(out)
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be at least 1, got {limit}")
    runs = campaign.runs[:limit] if limit else campaign.runs
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out, fmt)
    if store.exists() and not resume:
        raise ValueError(f"{out} already holds results of a campaign; pass --resume to continue it "
                         f"or choose another --out")
    store.load()
    wanted = {r["key"] for r in runs}
    redo = {k for k, row in store.rows.items() if retry_failed and row["status"] != "ok"}
    pending = [r for r in runs if r["key"] not in store.rows or r["key"] in redo]
    skipped = len(runs) - len(pending)
    _atomic_write_text(out / "campaign.json", json.dumps({
        "name": campaign.name, "file": str(campaign.path), "file_sha1": campaign.text_hash,
        "runs_in_campaign": len(campaign.runs), "runs_selected": len(runs), "varied": campaign.varied,
        "criteria": campaign.criteria}, indent=2))
    shutil.copyfile(campaign.path, out / "campaign.toml")
    log(f"campaign {campaign.name}: {len(runs)} runs"
        + (f" (first {limit} of {len(campaign.runs)})" if limit else "")
        + (f", {skipped} already in {store.table.name}" if resume else "") + f", {len(pending)} to run")

    own_client = client is None
    cluster = None
    interrupted = False
    wall0 = time.perf_counter()
    previous = signal.getsignal(signal.SIGTERM)
    progress_bar = None
    try:
        if pending:
            _quiet_distributed()
            # SIGTERM (a batch system stopping us) ends the campaign like Ctrl-C
            signal.signal(signal.SIGTERM, _raise_interrupt)
            if own_client:
                client, cluster = start_client(workers, scheduler)
            n_workers = len(client.scheduler_info().get("workers", {}))
            log(f"dask: {n_workers} workers" + (f" at {scheduler}" if scheduler else " (LocalCluster)"))
            progress_bar = _Progress(len(pending), progress, log)

            def record(row):
                store.add(row)
                store.flush()
                progress_bar.update(row)

            collect(client, pending, campaign.criteria, record)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        if progress_bar is not None:
            progress_bar.close()
        store.close()
        if own_client and client is not None:
            try:
                client.close(timeout=10)
            except Exception:
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=10)
            except Exception:
                pass
    wall = time.perf_counter() - wall0
    rows = [row for key, row in store.rows.items() if key in wanted]
    ran = len(pending) - (len([r for r in pending if r["key"] not in store.rows]))
    from harness.sweep.report import summarize, write_figures, write_summary
    summary = summarize(rows, campaign)
    summary.update(runs_this_session=ran, wall_s_this_session=wall, interrupted=interrupted,
                   results=str(store.table))
    write_summary(out, summary)
    if figures and rows:
        summary["figures"] = write_figures(out, rows, campaign, store.worst)
        write_summary(out, summary)
    if interrupted:
        raise KeyboardInterrupt(f"interrupted after {ran} of {len(pending)} runs; {len(rows)} recorded in "
                                f"{store.journal} (use --resume)")
    return summary


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


# ---------------------------------------------------------------- bench

def run_bench(campaign: Campaign, runs: int, out: Path, log=print, worker_counts=(1, 2)) -> dict:
    """Throughput with 1 and 2 workers on the same runs, and memory per worker process over them.

    Each configuration gets a fresh LocalCluster; one warm-up run per worker
    (FMU extraction and loading, imports) is left out of the timed runs.
    """
    from distributed import wait
    if len(campaign.runs) < runs:
        raise ValueError(f"--bench-runs {runs}: the campaign has only {len(campaign.runs)} runs")
    result = {"campaign": campaign.name, "runs": runs, "cores": os.cpu_count(),
              "load_average_before": list(os.getloadavg()), "configurations": []}
    for n in worker_counts:
        client, cluster = start_client(n)
        _quiet_distributed()
        try:
            warm = [client.submit(execute_run, campaign.runs[0], campaign.criteria, pure=False,
                                  workers=[w], key=f"bench-warm-{n}-{i}")
                    for i, w in enumerate(client.scheduler_info()["workers"])]
            wait(warm)
            tic = time.perf_counter()
            rows = []
            collect(client, campaign.runs[:runs], campaign.criteria, rows.append, key_prefix=f"bench-{n}")
            wall = time.perf_counter() - tic
        finally:
            client.close()
            cluster.close()
        memory = _memory_per_worker(rows)
        conf = {"workers": n, "wall_s": wall, "runs_per_min": 60 * runs / wall,
                "failed": sum(r["status"] != "ok" for r in rows),
                "run_wall_s_median": float(np.median([r["wall_s"] for r in rows])),
                "run_cpu_s_median": float(np.median([r["cpu_s"] for r in rows])),
                "fmu_loads_per_process": max(r["fmu_loads_in_process"] for r in rows),
                "worker_processes": len({r["pid"] for r in rows}),
                "memory": memory}
        result["configurations"].append(conf)
        log(f"{n} worker{'s' if n > 1 else ''}: {runs} runs in {wall:.1f} s = {conf['runs_per_min']:.0f} runs/min "
            f"(median run {conf['run_wall_s_median']:.3f} s wall, {conf['run_cpu_s_median']:.3f} s CPU; "
            f"{conf['failed']} failed; FMU loads per worker process {conf['fmu_loads_per_process']}; "
            f"{conf['worker_processes']} worker processes)")
        for pid, m in memory.items():
            log(f"  worker pid {pid}: {m['runs']} runs, RSS {m['rss_mb_first']:.0f} MB after its first run, "
                f"{m['rss_mb_last']:.0f} MB after its last (max {m['rss_mb_max']:.0f}); "
                f"growth over its second half {m['rss_mb_growth_second_half']:+.1f} MB "
                f"({m['rss_mb_per_run_second_half']:+.3f} MB/run)")
    confs = result["configurations"]
    if len(confs) >= 2:
        result["scaling_ratio"] = confs[1]["runs_per_min"] / confs[0]["runs_per_min"]
        log(f"scaling {confs[1]['workers']} workers / {confs[0]['workers']}: {result['scaling_ratio']:.2f}x")
    result["load_average_after"] = list(os.getloadavg())
    log(f"load average before {result['load_average_before'][0]:.2f}, after {result['load_average_after'][0]:.2f} "
        f"on {result['cores']} cores (a shared machine: other jobs take cores too)")
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(out / "bench.json", json.dumps(result, indent=2))
    return result


def _memory_per_worker(rows: list[dict]) -> dict:
    """Per worker process: RSS after each of its runs (first, last, max, growth over the second half)."""
    by_pid = {}
    for r in rows:
        by_pid.setdefault(r["pid"], []).append((r["runs_in_process"], r["rss_mb"]))
    memory = {}
    for pid, samples in by_pid.items():
        samples.sort()
        rss = [s[1] for s in samples]
        half = len(rss) // 2
        memory[str(pid)] = {"runs": len(rss), "rss_mb_first": rss[0], "rss_mb_last": rss[-1],
                            "rss_mb_max": max(rss),
                            "rss_mb_growth_second_half": rss[-1] - rss[half] if len(rss) > 1 else 0.0,
                            "rss_mb_per_run_second_half": ((rss[-1] - rss[half]) / (len(rss) - 1 - half)
                                                           if len(rss) - 1 > half else 0.0)}
    return memory
