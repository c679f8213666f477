"""reacher.py through --launcher slurm: submitit's local executor runs the code path of a SLURM job array."""

import os
import signal
import subprocess
import sys
import time

import pytest
import submitit  # noqa: F401  (imported here, not under a test's captured output: its logger keeps the stream)

import plots
import reacher

from test_reacher import run_cli
from test_reacher_runs import session_alive


CLUSTER = ["--rewards", "dense", "--seeds", "1", "2", "--n-demos", "5", "--eval-episodes", "1",
           "--eval-every", "300", "--episode-len", "120", "--learning-starts", "200", "--total-timesteps",
           "900"]


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory):
    """The runs of CLUSTER made by --launcher local, one after another in this process (--workers 1 gives
    the bytes of --workers 2): what the cluster's must equal."""
    import reacher
    import runs

    run_dir = tmp_path_factory.mktemp("local")
    reacher.main(runs.cli(reacher.Args, reacher.PRESETS, reacher.__doc__,
                          argv=[*CLUSTER, "--run-dir", str(run_dir), "--workers", "1"]))
    return run_dir / "reacher" / "dense"


@pytest.mark.slow  # `python -m pytest -m slow`
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_jobs_through_submitit_killed_mid_run_and_resubmitted_end_as_local_runs_and_plot_only_gathers_them(
        repo_root, tmp_path, local_runs, command):
    """submitit's local executor runs the code path of --launcher slurm. Its jobs, killed mid-run as SLURM
    preemption does (SIGTERM, which submitit lets pass, then SIGKILL), then resubmitted by the same
    command, resume and write the files, and the metrics.csv, of runs never stopped."""
    argv = [*CLUSTER, "--run-dir", str(tmp_path), "--launcher", "slurm", "--slurm.cluster", "local"]
    with open(tmp_path / "submit.log", "w") as log:  # a file: the jobs inherit it and write on
        proc = subprocess.Popen([sys.executable, "reacher.py", *argv], cwd=repo_root, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        proc.wait(timeout=120)  # without --wait it returns once the jobs are submitted
    out = (tmp_path / "submit.log").read_text()
    assert proc.returncode == 0 and "submitted 2 runs" in out and "--plot-only" in out, out[-2000:]
    assert f"their logs: {tmp_path / 'reacher' / 'slurm'}" in out  # the folder, not a descriptor
    runs = [tmp_path / "reacher" / "dense" / f"seed{seed}" for seed in (1, 2)]
    deadline = time.time() + 120
    while not all((run / "checkpoint.pt").exists() for run in runs) and time.time() < deadline:
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGTERM)  # the jobs and submitit's controllers, still in the command's group
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    deadline = time.time() + 10
    while session_alive(proc.pid) and time.time() < deadline:
        time.sleep(0.2)
    assert not session_alive(proc.pid) and not any((run / "metrics.csv").exists() for run in runs)
    again = run_cli(*argv, "--wait", cwd=repo_root)
    assert again.returncode == 0 and "| dense (4) |" in again.stdout, again.stderr[-2000:]
    logs = "".join(p.read_text() for p in (tmp_path / "reacher" / "slurm").glob("*_log.out"))
    assert logs.count("resumed from step") == 2
    for run in runs:
        local = local_runs / run.name
        assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in local.iterdir())
        assert list(plots.read_metrics(run / "metrics.csv")["step"]) == list(range(300, 901, 300))
        assert (run / "metrics.csv").read_bytes() == (local / "metrics.csv").read_bytes()
    code, _ = command(reacher, *CLUSTER, "--run-dir", tmp_path, "--plot-only")
    gathered = command.out
    assert code == 0 and "| dense (4) |" in gathered and "| 2 |" in gathered


def test_the_sbatch_script_asks_for_the_cpus_time_and_array_of_the_command(tmp_path, command):
    code, err = command(reacher, "--rewards", "dense", "sparse", "--seeds", "1", "2", "--n-demos", "5",
                        "--run-dir", tmp_path, "--launcher", "slurm", "--slurm.sbatch-only", "--slurm.cpus", "3",
                        "--slurm.time", "90", "--slurm.partition", "long", "--slurm.mem-gb", "6")
    out = command.out
    assert code == 0, err[-2000:]
    for line in ("#SBATCH --array=0-3%4", "#SBATCH --cpus-per-task=3", "#SBATCH --time=90",
                 "#SBATCH --partition=long", "#SBATCH --mem=6GB", "#SBATCH --signal=USR2@120"):
        assert line in out.splitlines()
    assert "submitted" not in out and not list(tmp_path.glob("reacher/slurm/*.pkl"))  # none submitted
