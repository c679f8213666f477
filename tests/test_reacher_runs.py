"""Reacher's runs end to end: the same seed, stopped and resumed, damaged files, the command line with two
workers, interrupted (a file of its own so that pytest-xdist can give these slow tests and test_reacher.py's
to different cores)."""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import common
import runs
from conftest import stop_at_first_checkpoint
import reacher


@pytest.mark.slow
@pytest.mark.parametrize("fast", [False, True])
def test_same_seed_gives_identical_metrics(tmp_path, fast):
    args = replace(reacher.Args(), total_timesteps=800, learning_starts=200, eval_every=400, eval_episodes=2,
                   episode_len=100, job=runs.RunOptions(fast=fast))
    for out in ("a", "b"):
        reacher.train_run(args, runs.Run("dense", 3, str(tmp_path / out)))
    a, b = ((tmp_path / out / "metrics.csv").read_bytes() for out in ("a", "b"))
    assert a == b and len(a.splitlines()) == 3  # byte-identical: the wall-clock sps is in timing.csv


@pytest.mark.slow
def test_a_stopped_run_resumes_to_the_same_metrics(tmp_path, assert_resumes_identically):
    args = replace(reacher.Args(), total_timesteps=900, learning_starts=200, eval_every=300, eval_episodes=1,
                   episode_len=120)
    assert assert_resumes_identically(reacher.train_run, args, "dense", tmp_path) == [360, 600]


@pytest.mark.slow
def test_a_stopped_gaifo_run_resumes_to_the_same_metrics(tmp_path, assert_resumes_identically):
    """GAIfO's D, its Adam and the expert batches it drew come back with the rest."""
    args = replace(reacher.Args(), total_timesteps=900, learning_starts=200, eval_every=300, eval_episodes=1,
                   episode_len=120)
    common.save_npz(tmp_path / "demos.npz", states=reacher.generate_demos(args, episodes=5)[0])
    demos = str(tmp_path / "demos.npz")
    assert assert_resumes_identically(reacher.train_curve, args, "gaifo", tmp_path, demos=demos) == [360, 600]


DAMAGE_ARGS = replace(reacher.Args(), total_timesteps=600, learning_starts=200, eval_every=300, eval_episodes=1,
                      episode_len=120)


@pytest.fixture(scope="module")
def whole_and_stopped(tmp_path_factory):
    """A run never stopped, and the same run stopped as a kill would, right after its first checkpoint."""
    tmp = tmp_path_factory.mktemp("damage")
    whole = runs.Run("dense", 3, str(tmp / "whole"))
    stopped = runs.Run("dense", 3, str(tmp / "stopped"))
    reacher.train_run(DAMAGE_ARGS, whole)
    with pytest.MonkeyPatch.context() as patch:
        stop_at_first_checkpoint(patch)
        with pytest.raises(KeyboardInterrupt):
            reacher.train_run(DAMAGE_ARGS, stopped)
    return Path(whole.out), Path(stopped.out)


@pytest.mark.slow
def test_replay_files_of_another_seed_are_refused_and_each_run_ends_as_if_never_stopped(tmp_path, monkeypatch,
                                                                                        capsys):
    """Round four: two seeds stopped at their first checkpoint, their replay folders swapped: each refuses the
    other's replay memory in one line (its files carry the run's identity) and starts anew."""
    folders = {}
    for seed in (1, 2):
        for kind in ("whole", "stopped"):
            out = tmp_path / f"{kind}{seed}"
            out.mkdir()
            (out / "config.partial.json").write_text(f'{{"seed": {seed}}}')  # as plan_runs writes it
            folders[kind, seed] = runs.Run("dense", seed, str(out))
        reacher.train_run(DAMAGE_ARGS, folders["whole", seed])
        with pytest.MonkeyPatch.context() as patch:
            stop_at_first_checkpoint(patch)
            with pytest.raises(KeyboardInterrupt):
                reacher.train_run(DAMAGE_ARGS, folders["stopped", seed])
    one, two = (Path(folders["stopped", seed].out) / "replay" for seed in (1, 2))
    one.rename(tmp_path / "swap")
    two.rename(one)
    (tmp_path / "swap").rename(two)
    for seed in (1, 2):
        capsys.readouterr()
        reacher.train_run(DAMAGE_ARGS, folders["stopped", seed])
        assert "written by another run" in capsys.readouterr().out
        made, whole = (Path(folders[kind, seed].out) / "metrics.csv" for kind in ("stopped", "whole"))
        assert made.read_bytes() == whole.read_bytes()


@pytest.mark.slow
def test_a_replay_file_changed_at_any_byte_is_read_whole_or_refused_in_one_line(whole_and_stopped, tmp_path,
                                                                                 capsys):
    """Round four: bytes spread over the checkpoint's replay file (every len/60th) changed in turn (a byte inside the compressed
    data makes zlib, not the CRC, complain; the compression-method byte, an unsupported method): the checkpoint is
    read whole or the run starts anew, in one line, never a traceback; one such run, given again, ends with
    the metrics.csv of a run never stopped."""
    whole, stopped_once = whole_and_stopped
    (replay,) = (stopped_once / "replay").glob("*.npz")
    original = replay.read_bytes()
    memory = reacher.ReplayBuffer(min(DAMAGE_ARGS.buffer_size, DAMAGE_ARGS.total_timesteps), 7, 2)
    kinds = set()
    for offset in range(0, len(original), len(original) // 60 + 1):
        copy = tmp_path / f"at{offset}"
        shutil.copytree(stopped_once, copy, ignore=shutil.ignore_patterns("tensorboard*"))
        damaged = bytearray(original)
        damaged[offset] ^= 0xFF
        (copy / "replay" / replay.name).write_bytes(bytes(damaged))
        capsys.readouterr()
        resumed = runs.load_checkpoint(copy, {}, {}, memory, columns=[c for c in reacher.METRICS if c != "sps"])
        said = capsys.readouterr().out
        assert (resumed is None and "its replay memory cannot be read" in said) or "resumed from step" in said
        if resumed is None:
            kinds.add(re.search(r"as npz \((\w+)", said).group(1))
        shutil.rmtree(copy)
    assert {"BadZipFile", "error"} <= kinds, kinds  # zipfile's and zlib's
    stopped = runs.Run("dense", 3, str(tmp_path / "stopped"))
    shutil.copytree(stopped_once, stopped.out)
    (Path(stopped.out) / "replay" / replay.name).write_bytes(original[:60] + bytes([original[60] ^ 0xFF]) + original[61:])
    reacher.train_run(DAMAGE_ARGS, stopped)
    assert (Path(stopped.out) / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes()


@pytest.mark.slow
@pytest.mark.parametrize("damage, message", [
    (b"", "its replay memory cannot be read"),
    (b"PK\x03\x04 not a zip", "its replay memory cannot be read"),
    ("misfit", "its replay memory cannot be read"),
    ("deleted", "one is missing"),
    ("junk row", "holds a damaged one"),
    ("lost row", "lost rows of its checkpoint"),
])
def test_a_damaged_replay_file_makes_the_run_start_anew_with_one_line(whole_and_stopped, tmp_path, capsys, damage,
                                                                     message):
    """A replay file cut short, garbage, holding arrays of another shape or deleted, or metrics.partial.csv
    with a row damaged or lost: the run says so in one line and starts anew, to the metrics.csv of a run
    never stopped (no traceback on every rerun, no rows silently changed or missing)."""
    whole, stopped_once = whole_and_stopped
    shutil.copytree(stopped_once, tmp_path / "stopped")  # each damage to a copy of the one stopped run
    stopped = runs.Run("dense", 3, str(tmp_path / "stopped"))
    (replay,) = (Path(stopped.out) / "replay").glob("*.npz")
    rows = Path(stopped.out) / "metrics.partial.csv"
    if damage == "misfit":  # a readable file whose arrays do not fit the memory
        common.save_npz(replay, slots=np.arange(3), obs=np.zeros((3, 2), np.float32))
    elif damage == "deleted":
        replay.unlink()
    elif damage in ("junk row", "lost row"):
        header = rows.read_text().splitlines()[0]  # the checkpoint's one row: damaged, or lost
        rows.write_text(header + ("\nstep,junk\n" if damage == "junk row" else "\n"))
    else:
        replay.write_bytes(damage)
    capsys.readouterr()
    reacher.train_run(DAMAGE_ARGS, stopped)
    assert message in capsys.readouterr().out
    assert (Path(stopped.out) / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes()


def session_processes(sid):
    """{pid: (parent pid, command line)} of the running processes of session `sid` (the run's workers
    included)."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            found[int(stat.parent.name)] = (int(fields[1]), cmdline)
    return found


def session_alive(sid):
    """Is any process of session `sid` still running (the run's workers included)?"""
    return bool(session_processes(sid))


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
@pytest.mark.parametrize("sig, presses", [(signal.SIGINT, 1), (signal.SIGINT, 2), (signal.SIGTERM, 1),
                                          (signal.SIGKILL, 1)])
def test_interrupted_run_stops_every_worker_and_keeps_no_half_file(repo_root, tmp_path, sig, presses):
    """Ctrl-C (the whole group; once, or twice quickly), kill, and kill -9 of the main process only (what
    the OOM killer does): no process of the run survives it, and no unfinished run looks finished."""
    argv = ["--run-dir", str(tmp_path), "--rewards", "dense", "sparse", "--total-timesteps", "50000",
            "--eval-every", "200", "--eval-episodes", "1", "--episode-len", "100", "--n-demos", "5",
            "--workers", "2"]
    proc = subprocess.Popen([sys.executable, "reacher.py", *argv], cwd=repo_root, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while len(list(tmp_path.glob("reacher/*/seed1/metrics.partial.csv"))) < 2 and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    # the workers fork from one fork server that imported torch, the script's child (runs.worker_context)
    processes = session_processes(proc.pid)
    servers = [pid for pid, (parent, cmdline) in processes.items() if parent == proc.pid and "forkserver" in cmdline]
    assert len(servers) == 1, processes
    assert sum(parent == servers[0] for parent, _ in processes.values()) == 2, processes  # its forks
    if sig == signal.SIGINT:
        for press in range(presses):
            os.killpg(proc.pid, sig)  # Ctrl-C hits the whole group
            time.sleep(0.2)
    else:
        proc.send_signal(sig)  # the main process only
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    else:
        assert proc.returncode == 1 and "interrupted" in err and "Traceback" not in err
    deadline = time.time() + 10  # the workers die with their parent (PR_SET_PDEATHSIG)
    while session_alive(proc.pid) and time.time() < deadline:
        time.sleep(0.2)
    assert not session_alive(proc.pid)
    for name in ("dense", "sparse"):
        assert not (tmp_path / "reacher" / name / "seed1" / "metrics.csv").exists()
