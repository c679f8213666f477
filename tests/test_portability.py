"""The scripts start where Linux's own modules are missing, as on Windows: no fcntl, no fork server, no CPU
affinity call. Each interpreter of the test (the script's, its worker processes') gets them taken away by a
sitecustomize.py, which Python imports first; the run must then end as on Linux, with the same files."""

import subprocess
import sys
from pathlib import Path

import pytest

import plots
from conftest import HAVE_GAME, as_on_windows

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # three interpreters that import torch
def test_without_fcntl_a_run_folder_is_locked_by_a_file_lock_that_a_second_process_respects(tmp_path):
    """The run folder's lock (filelock) where there is no fcntl: held by one process, another skips the run."""
    env = as_on_windows(tmp_path)
    code = f"""
import sys; sys.path.insert(0, {str(ROOT)!r})
from pathlib import Path
import runs
out = Path({str(tmp_path / "run")!r})
out.mkdir(exist_ok=True)
print(runs.lock(out))
sys.stdout.flush()
sys.stdin.readline()
"""
    first = subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    assert first.stdout.readline().strip() == "True"
    second = subprocess.run([sys.executable, "-c", code], env=env, input="\n", capture_output=True, text=True,
                            timeout=60)
    assert second.stdout.split()[0] == "False", second.stderr  # held by the first
    first.communicate("\n", timeout=60)
    third = subprocess.run([sys.executable, "-c", code], env=env, input="\n", capture_output=True, text=True,
                           timeout=60)
    assert third.stdout.split()[0] == "True", third.stderr  # the first has ended: free again


@pytest.mark.slow
def test_mario_runs_its_smoke_preset_without_linux_only_modules(tmp_path):
    """A3C's processes spawned, and the internal model: the proposed curve (the pool of runs, spawned:
    test_reacher.py's every-curve smoke test runs as on Windows)."""
    if not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    argv = [sys.executable, "mario.py", "--preset", "smoke", "--workers", "2", "--run-dir", str(tmp_path),
            "--rewards", "proposed"]
    out = subprocess.run(argv, cwd=ROOT, env=as_on_windows(tmp_path), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    exp = tmp_path / "mario_smoke"
    assert (exp / "figure.png").stat().st_size > 0 and (exp / "summary.md").exists()
    assert len(plots.read_metrics(exp / "proposed" / "seed1" / "metrics.csv")["step"]) >= 1
