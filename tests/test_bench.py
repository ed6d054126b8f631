"""The GPU benchmark scripts run to their report line on this CPU at toy size: a script that
breaks after its measurement (as bench/train_throughput.py once did, in its final print) costs a
whole device call, so this runs before any is spent."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_train_throughput_reports_its_line():
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "train_throughput.py"), "--preset", "cpu-smoke",
                        "--variant", "truestate", "--agents", "2", "--iters-per-chunk", "1", "--chunks", "1"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "env steps/s (all seeds)" in p.stdout and "value loss finite: True" in p.stdout, p.stdout[-2000:]
