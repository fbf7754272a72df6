"""`cwbc -v` shows the library's log on stderr and leaves the results on stdout; without it the
library stays quiet."""

from __future__ import annotations

import subprocess
import sys


def _simulate(tmp_path, *flags):
    args = "simulate --scenario circle --duration 0.2 --no-figures --quiet".split()
    cmd = [sys.executable, "-m", "cwbc_cli.main", *flags, *args, "--out", str(tmp_path)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_verbose_logs_to_stderr_only(tmp_path):
    loud = _simulate(tmp_path / "a", "-v")
    assert loud.returncode == 0, loud.stderr
    assert "cwbc.experiment" in loud.stderr and "1 task(s) on" in loud.stderr
    assert "cwbc.experiment" not in loud.stdout and "tip RMSE" in loud.stdout
    quiet = _simulate(tmp_path / "b")
    assert quiet.returncode == 0 and "cwbc.experiment" not in quiet.stderr
