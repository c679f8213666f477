"""Mario's command line end to end: tiny multi-worker runs, through submitit, stopped and resumed (a file
of its own so that pytest-xdist can give these slow tests and test_mario.py's to different cores)."""

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import common
import plots
import runs
from conftest import board_scalars, gif_frames, needs_game
import mario

pytestmark = pytest.mark.slow  # `python -m pytest -m slow`

@needs_game
def test_a_failing_worker_stops_the_run_with_its_error(tmp_path):
    bad = tmp_path / "internal_model.pt"
    bad.write_bytes(b"not a model")
    args = replace(mario.Args(), job=runs.RunOptions(workers=2), total_timesteps=10 ** 6, rollout_len=5)
    run = runs.Run("proposed", 1, str(tmp_path / "run"), bad, zeta=0.02)
    with pytest.raises(
        RuntimeError, match="(?s)proposed seed 1: worker .*internal_model.pt: not a readable model"
    ):
        mario.train_run(args, run)
    assert not mario.torch.multiprocessing.active_children()  # no orphans


TINY = ["--workers", "2", "--rollout-len", "10", "--episode-len", "60", "--n-videos", "2", "--search-budget",
        "100", "--model-filters", "4", "--model-epochs", "1", "--random-episodes", "1", "--seeds", "1"]


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("tiny")  # shared: the later tests reuse the first one's videos and model


@needs_game
def test_the_smoke_preset_runs_every_curve_on_two_workers_and_a_second_command_reuses_them(repo_root, tiny_dir):
    """Every curve end to end (the quick suite runs two, on one worker), GIFs, TensorBoard beside each
    metrics.csv, and the finished runs reused by the same command."""
    argv = [sys.executable, "mario.py", "--preset", "smoke", "--workers", "2", "--total-timesteps", "40",
            "--run-dir", str(tiny_dir), "--gif"]
    out = subprocess.run(argv, cwd=repo_root, capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    exp = tiny_dir / "mario_smoke"
    assert "proposed" in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000
    assert "| proposed (17) max(0, -e + zeta)" in (exp / "reward_analysis.md").read_text()
    assert (exp / "reward_series.png").stat().st_size > 10_000
    for name in mario.CURVES:
        metrics = plots.read_metrics(exp / name / "seed1" / "metrics.csv")
        assert list(metrics["step"]) == [0, 20, 40] and (metrics["score"] >= 40).all(), name  # x starts at 40
        assert (exp / name / "seed1" / "config.json").exists()
        board = board_scalars(exp / name / "seed1")  # TensorBoard has each evaluation, at the CSV's steps
        assert [step for step, _ in board["charts/score"]] == [0, 20, 40], name
        assert np.allclose([v for _, v in board["charts/score"]], metrics["score"], rtol=1e-5), name
        if name != "bco":  # BCO clones: no A3C, no losses
            assert (metrics["snapshot_step"] >= metrics["step"]).all()
            # an interval no worker stepped in has no means at all (the workers may pass both steps before the
            # evaluator's first snapshot); every other one has finite losses
            stepped = np.isfinite(metrics["reward_mean"][1:])
            assert stepped.any(), name
            for loss in ("value_loss", "entropy"):
                assert np.isfinite(metrics[loss][1:][stepped]).all(), (name, loss)
                assert np.isnan(metrics[loss][1:][~stepped]).all(), (name, loss)
        frames, size = gif_frames(exp / name / "seed1" / "policy.gif")  # one a step of the greedy episode
        assert 1 <= frames <= 60 and size == (128, 120)
    again = subprocess.run(argv, cwd=repo_root, capture_output=True, text=True, timeout=400)
    assert again.returncode == 0
    assert again.stdout.count("finished earlier with the same settings") == len(mario.CURVES)


@needs_game
def test_two_seeds_through_submitit_write_what_a_local_run_writes(repo_root, tiny_dir):
    """submitit's local executor runs the code path of --launcher slurm (one job a run, --workers CPUs)."""
    argv = [sys.executable, "mario.py", *TINY[:-2], "--run-dir", str(tiny_dir), "--exp-name", "cluster",
            "--rewards", "position", "--seeds", "1", "2", "--total-timesteps", "40", "--eval-every", "20",
            "--gif"]
    out = subprocess.run([*argv, "--launcher", "slurm", "--slurm.cluster", "local", "--wait"], cwd=repo_root,
                         capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "submitted 2 runs" in out.stdout and "| Δposition (dense) |" in out.stdout
    local = tiny_dir / "mario_smoke" / "position" / "seed1"  # the local run of the smoke test above
    for seed in (1, 2):
        run = tiny_dir / "cluster" / "position" / f"seed{seed}"
        assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in local.iterdir())
        assert list(plots.read_metrics(run / "metrics.csv")["step"]) == [0, 20, 40]
    gathered = subprocess.run([*argv, "--plot-only"], cwd=repo_root, capture_output=True, text=True,
                              timeout=400)
    assert gathered.returncode == 0 and "| 2 |" in gathered.stdout


def interrupt_when(argv, cwd, partial, ready):
    """Start the command, Ctrl-C it once ready(the lines of metrics.partial.csv) holds; its stdout."""
    proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not (partial.exists() and ready(partial.read_text().splitlines())):
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "interrupted" in err and "Traceback" not in err, err[-3000:]
    # no worker or evaluator outlives the run (multiprocessing's helper leaves at once)
    deadline = time.time() + 15
    while _group(proc.pid) and time.time() < deadline:
        time.sleep(0.2)
    assert not _group(proc.pid), [Path(f"/proc/{pid}/cmdline").read_bytes()[:200] for pid in _group(proc.pid)]
    return out


@needs_game
def test_ctrl_c_stops_every_process_and_the_same_command_resumes_from_the_last_evaluation(repo_root,
                                                                                        tiny_dir):
    """A GAIfO run: its checkpoint holds GAIfO's shared D and D's Adam beside the policy's. Stopped again,
    its metrics.partial.csv's header changed: the next command starts it anew, in one line."""
    argv = [sys.executable, "mario.py", *TINY, "--run-dir", str(tiny_dir), "--exp-name", "stopped",
            "--rewards", "gaifo", "--total-timesteps", "1000000", "--eval-every", "20"]
    partial = tiny_dir / "stopped" / "gaifo" / "seed1" / "metrics.partial.csv"
    interrupt_when(argv, repo_root, partial, lambda lines: len(lines) > 3)
    assert not (partial.parent / "metrics.csv").exists()
    first = partial.read_text().splitlines()
    checkpoint = common.read_pt(partial.parent / "checkpoint.pt")
    assert checkpoint["step"] >= 40 and checkpoint["values"]["counter"] >= checkpoint["step"]
    assert set(checkpoint["modules"]) == {"model", "d"} and float(checkpoint["values"]["adam"]["d"][0]["step"]) > 0
    out = interrupt_when(argv, repo_root, partial, lambda lines: len(lines) > len(first))
    assert f"resumed from step {checkpoint['step']}" in out
    rows = plots.read_metrics(partial)
    assert list(rows["step"]) == list(range(0, int(rows["step"][-1]) + 1, 20))  # none lost, none twice
    kept = [r for r in first if r[0].isdigit() and int(r.split(",")[0]) <= checkpoint["step"]]
    assert partial.read_text().splitlines()[1:len(kept) + 1] == kept  # the rows up to the checkpoint stay
    assert rows["snapshot_step"][len(kept)] >= checkpoint["values"]["counter"]  # the shared model went on
    # round four: Mario's resume checks the header of its metrics.partial.csv, as the other scripts' do (it
    # resumed from the checkpoint, and its metrics.csv would have held the later rows only)
    assert (partial.parent / "checkpoint.pt").exists()
    lines = partial.read_text().splitlines()
    partial.write_text(partial.read_text().replace("score", "SCORE", 1))
    # stopped once it has written its first row anew (the header back, the row of step 0)
    out = interrupt_when(argv, repo_root, partial, lambda new: len(new) > 1 and new[0] == lines[0])
    assert "has another header than the run writes, the run starts anew" in out and "resumed from" not in out
    assert partial.read_text().splitlines()[0] == lines[0] and partial.read_text().splitlines()[1].startswith("0,")


@needs_game
def test_a_hard_kill_of_the_script_leaves_no_process_behind(repo_root, tiny_dir):
    """kill -9 gives the script no chance to stop anything: its forkserver, workers and evaluator must end
    by themselves (the workers hold no pipe that keeps the server alive; they die with it)."""
    argv = [sys.executable, "mario.py", *TINY, "--run-dir", str(tiny_dir), "--exp-name", "killed",
            "--rewards", "position", "--total-timesteps", "1000000", "--eval-every", "20"]
    partial = tiny_dir / "killed" / "position" / "seed1" / "metrics.partial.csv"
    proc = subprocess.Popen(argv, cwd=repo_root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and (not partial.exists() or len(partial.read_text().splitlines()) < 3):
        time.sleep(0.5)
    assert len(_group(proc.pid)) >= 4  # the script, the server, two workers and the evaluator
    proc.kill()
    proc.wait()
    deadline = time.time() + 15
    while _group(proc.pid) and time.time() < deadline:
        time.sleep(0.2)
    assert not _group(proc.pid), [Path(f"/proc/{pid}/cmdline").read_bytes()[:200] for pid in _group(proc.pid)]


@needs_game
def test_a_killed_worker_of_a_one_worker_run_stops_the_script_in_one_line(repo_root, tiny_dir):
    """kill -9 of the only A3C worker: the evaluator would wait for its steps for good; the script says a
    process died and exits, as the other scripts do when a worker dies."""
    argv = [sys.executable, "mario.py", *TINY, "--workers", "1", "--run-dir", str(tiny_dir), "--exp-name",
            "worker_killed", "--rewards", "position", "--total-timesteps", "1000000", "--eval-every", "20"]
    partial = tiny_dir / "worker_killed" / "position" / "seed1" / "metrics.partial.csv"
    proc = subprocess.Popen(argv, cwd=repo_root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and (not partial.exists() or len(partial.read_text().splitlines()) < 3):
            time.sleep(0.5)
        server = [pid for pid in _group(proc.pid) if _parent(pid) == proc.pid]
        a3c = sorted(pid for pid in _group(proc.pid) if _parent(pid) in server)  # the worker first, then
        os.kill(a3c[0], signal.SIGKILL)  # the evaluator
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 1 and "Traceback" not in stderr
    assert "an A3C process died (exit code -9" in stderr.strip().splitlines()[-1]


def _parent(pid):
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _group(pgid):
    """The processes of a process group (Linux /proc)."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[2]) == pgid:
                members.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            pass
    return members
