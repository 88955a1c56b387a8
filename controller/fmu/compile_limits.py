"""Measure what an NMPC structure costs to build: ``python -m controller.fmu.compile_limits N:KMAX ...``.

The controller FMU generates and compiles the C/GMRES update for the
structural settings (n_horizon, kmax) it is given at fmi2ExitInitializationMode
(unless the bundle or the cache already holds it).  This times that build,
from a fresh cache, in a child process per structure (wall time and peak
resident memory of the child, compiler included), so the FMU's maxima
(MAX_N_HORIZON, MAX_KMAX in the slave) rest on measured figures.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time

_CHILD = """
import sys, warnings
from fmu_src.model.snake_model import SnakeModel
from controller import ControllerSettings, RollingController
warnings.simplefilter("ignore")
n, kmax, cache = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
RollingController.from_model(SnakeModel(k=5), ControllerSettings(n_horizon=n, kmax=kmax), cache_dir=cache)
"""


def measure(n_horizon: int, kmax: int, timeout: float = 300.0) -> dict:
    """Wall seconds and peak RSS (MB) of one cold build; timed_out if it ran past ``timeout``."""
    with tempfile.TemporaryDirectory(prefix="snake_rolling_compile_") as cache:
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        start = time.perf_counter()
        try:
            subprocess.run([sys.executable, "-c", _CHILD, str(n_horizon), str(kmax), cache],
                           check=True, timeout=timeout, capture_output=True)
            timed_out = False
        except subprocess.TimeoutExpired:
            timed_out = True
        wall = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # kB, max over children so far
    return {"n_horizon": n_horizon, "kmax": kmax, "wall_s": round(wall, 2),
            "peak_rss_mb": round(max(peak, before) / 1024, 1), "timed_out": timed_out}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("structures", nargs="+", help="N:KMAX pairs, e.g. 15:5 40:10")
    parser.add_argument("--timeout", type=float, default=300.0)
    args = parser.parse_args(argv)
    for item in args.structures:
        n, kmax = (int(v) for v in item.split(":"))
        print(json.dumps(measure(n, kmax, args.timeout)), flush=True)


if __name__ == "__main__":
    main()
