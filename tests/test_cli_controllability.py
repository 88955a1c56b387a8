"""`python -m harness controllability`: the Section 5.2 analysis as files."""
import csv
import subprocess
import sys

import numpy as np


def test_controllability_command_writes_csv_and_png(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "harness", "controllability", "--out", str(tmp_path), "--points", "250"],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    with open(tmp_path / "controllability.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["s_h", "det", "inv_cond"]
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (250, 3)
    assert data[0, 0] == 0.35 and abs(data[-1, 0] - 0.84590) < 1e-5
    assert np.all(data[:, 1] < 0)  # the paper's sign, on the whole interval
    assert np.all((data[:, 2] > 0) & (data[:, 2] <= 1))
    png = (tmp_path / "controllability.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_controllability_command_bad_k_is_one_line_error(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "harness", "controllability", "--out", str(tmp_path), "--k", "30"],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "k*l0" in lines[0] and "Traceback" not in result.stderr
