"""Round three of the fault cases: a result silently short, a damaged file used, work thrown away, signals. Each
test did what its name says fails before the fix (a row gone, a traceback, a file used as it was)."""

import os
import shutil
import signal
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest
import torch

import common
import reacher
import plots
import runs
from conftest import stop_at_first_checkpoint

ROOT = Path(__file__).resolve().parent.parent
ARGS = replace(reacher.Args(), total_timesteps=600, learning_starts=200, eval_every=300, eval_episodes=1,
               episode_len=120)


# --- a row never goes missing without a word ---------------------------------------------------------------

@pytest.mark.slow
def test_metrics_partial_deleted_mid_run_stops_the_run_and_the_next_one_loses_no_row(tmp_path, monkeypatch):
    whole = runs.Run("dense", 3, str(tmp_path / "whole"))
    reacher.train_run(ARGS, whole)
    run = runs.Run("dense", 3, str(tmp_path / "cut"))
    log = runs.MetricsLog.log

    def log_then_delete(self, **row):
        log(self, **row)
        (Path(run.out) / "metrics.partial.csv").unlink()  # a clean-up, right after the first row

    monkeypatch.setattr(runs.MetricsLog, "log", log_then_delete)
    with pytest.raises(OSError, match="metrics.partial.csv"):
        reacher.train_run(ARGS, run)
    assert not (Path(run.out) / "checkpoint.pt").exists()  # no checkpoint records the lost row as written
    monkeypatch.setattr(runs.MetricsLog, "log", log)
    reacher.train_run(ARGS, run)
    assert (Path(run.out) / "metrics.csv").read_bytes() == (Path(whole.out) / "metrics.csv").read_bytes()


@pytest.fixture(scope="module")
def whole_and_stopped(tmp_path_factory):
    """A run never stopped, and the same run stopped as a kill would, right after its first checkpoint."""
    tmp = tmp_path_factory.mktemp("stopped")
    whole = runs.Run("dense", 3, str(tmp / "whole"))
    reacher.train_run(ARGS, whole)
    stopped = runs.Run("dense", 3, str(tmp / "stopped"))
    with pytest.MonkeyPatch.context() as patch:
        stop_at_first_checkpoint(patch)
        with pytest.raises(KeyboardInterrupt):
            reacher.train_run(ARGS, stopped)
    return whole, stopped


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["header changed", "emptied", "random bytes", "timing: random bytes"])
def test_a_changed_or_emptied_metrics_partial_makes_the_resumed_run_start_anew_in_one_line(
        whole_and_stopped, tmp_path, capsys, damage):
    whole, stopped = whole_and_stopped
    shutil.copytree(stopped.out, tmp_path / "stopped")  # each damage to a copy of the one stopped run
    run = runs.Run("dense", 3, str(tmp_path / "stopped"))
    rows = Path(run.out) / ("timing.partial.csv" if damage.startswith("timing") else "metrics.partial.csv")
    if damage.endswith("random bytes"):  # round four: a UnicodeDecodeError on every rerun before
        rows.write_bytes(bytes(range(128, 256)) * 8)
    else:
        rows.write_text(rows.read_text().replace("score", "sc0re", 1) if damage == "header changed" else "")
    capsys.readouterr()
    reacher.train_run(ARGS, run)
    said = capsys.readouterr().out
    assert ("resumed from step" if damage.startswith("timing") else "the run starts anew") in said
    assert (Path(run.out) / "metrics.csv").read_bytes() == (Path(whole.out) / "metrics.csv").read_bytes()


def test_a_metrics_partial_emptied_while_the_run_goes_stops_it_at_the_next_row(tmp_path):
    log = runs.MetricsLog(tmp_path, ["step", "score", "sps"])
    log.log(step=100, score=0.5, sps=1.0)
    (tmp_path / "metrics.partial.csv").write_text("")  # `: > metrics.partial.csv`
    with pytest.raises(OSError, match=r"lost rows or was changed .*0 of 1 rows"):
        log.log(step=200, score=0.4, sps=1.0)


class _Args:
    """The settings plan_runs reads, for a run of 300 steps."""

    def __init__(self, **job):
        self.rewards = ("dense",)
        self.seeds = (1, 2)
        self.total_timesteps = 300
        self.eval_every = 100
        self.job = runs.RunOptions(**job)


def finished_run(out, steps, scores):
    log = runs.MetricsLog(out, ["step", "score", "sps"])
    for step, score in zip(steps, scores):
        log.log(step=step, score=score, sps=1.0)
    log.finish()


def test_a_finished_run_short_of_its_last_evaluation_is_run_again_and_left_out_of_the_figure(tmp_path, capsys,
                                                                                           monkeypatch):
    monkeypatch.setattr(runs, "settings", lambda args, curve=None: {"total_timesteps": args.total_timesteps,
                                                          "eval_every": args.eval_every})
    for run in runs.plan_runs(tmp_path, _Args(), {}):
        finished_run(run.out, [100, 200, 300], [0.3, 0.2, 0.1 * run.seed])
        runs.release_lock(run.out)
    cut = tmp_path / "dense" / "seed2" / "metrics.csv"
    cut.write_text("step,score\n100,0.3\n")  # cut to its first row
    capsys.readouterr()
    (rerun,) = runs.plan_runs(tmp_path, _Args(), {})
    out = capsys.readouterr().out
    assert rerun.seed == 2 and "seed 2: its metrics.csv ends at step 100, not at the last evaluation (300)" in out
    assert "seed 1: finished earlier with the same settings, reused" in out
    gathered = plots.gather_runs(tmp_path, ["dense"], runs.settings(_Args()))
    assert gathered["dense"][1].tolist() == [[0.3, 0.2, 0.1]]  # seed 1 alone, not seed 2's step-100 value
    assert "seed2: its metrics.csv ends at step 100" in capsys.readouterr().out


@pytest.mark.parametrize("content", ["", "step,score\n", "step,score\n100,junk\n", "step,score\n100\n",
                                     "\x00\x01garbage"])
def test_plot_only_names_an_empty_or_junk_metrics_csv_and_leaves_it_out(tmp_path, capsys, content):
    finished_run(tmp_path / "dense" / "seed1", [100], [0.5])
    (tmp_path / "dense" / "seed2").mkdir(parents=True)
    (tmp_path / "dense" / "seed2" / "metrics.csv").write_text(content)
    runs = plots.gather_runs(tmp_path, ["dense"])
    assert runs["dense"][1].tolist() == [[0.5]]
    assert "seed2: its metrics.csv" in capsys.readouterr().out


def test_plot_only_names_a_broken_config_json_and_leaves_the_run_out(tmp_path, capsys):
    finished_run(tmp_path / "dense" / "seed1", [300], [0.5])
    (tmp_path / "dense" / "seed1" / "config.json").write_text("{broken")
    assert plots.gather_runs(tmp_path, ["dense"], {"total_timesteps": 300}) == {}
    said = capsys.readouterr().out
    assert "config.json: damaged, it does not read as json (JSONDecodeError" in said and "left out" in said


@pytest.mark.slow
def test_a_last_shorter_interval_is_evaluated(tmp_path):
    args = replace(ARGS, total_timesteps=650)
    reacher.train_run(args, runs.Run("dense", 3, str(tmp_path)))
    assert plots.read_metrics(tmp_path / "metrics.csv")["step"].tolist() == [300, 600, 650]


# --- every file read back is checked whole --------------------------------------------------------------------

def change_a_weight_byte(path):
    """One byte inside a stored tensor of a torch file (a zip), its checksum left as it was."""
    with zipfile.ZipFile(path) as archive:
        member = max(archive.infolist(), key=lambda i: i.file_size)  # the largest tensor's bytes
    data = bytearray(path.read_bytes())
    start = member.header_offset + 30 + len(member.filename.encode()) + len(member.extra)
    data[start + member.file_size // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_cached_model_with_one_changed_weight_byte_is_made_again(tmp_path, capsys):
    path = tmp_path / "model.pt"
    common.save_torch(path, common.model_file(torch.nn.Linear(50, 50), in_features=50, out_features=50))
    change_a_weight_byte(path)
    runs.cached(path, lambda: common.model_file(torch.nn.Linear(2, 2), in_features=2, out_features=2))
    assert "a damaged cache file (it does not read), made again" in capsys.readouterr().out
    assert common.load_model(path, torch.nn.Linear).in_features == 2


def test_a_checkpoint_with_one_changed_byte_is_named_and_the_run_starts_anew(tmp_path, capsys):
    net = torch.nn.Linear(50, 50)
    runs.save_checkpoint(tmp_path, 100, {"net": net}, {})
    change_a_weight_byte(tmp_path / "checkpoint.pt")
    assert runs.load_checkpoint(tmp_path, {"net": net}, {}) is None
    said = capsys.readouterr().out
    assert "checkpoint.pt: damaged, it does not read as a torch file" in said and "the run starts anew" in said


def test_a_model_file_of_another_version_is_named_with_what_to_do(tmp_path):
    path = tmp_path / "proposed_0123.pt"
    common.save_torch(path, {"init": {"bogus": 1}, "state": {}})
    with pytest.raises(common.DemoError, match=r"proposed_0123.pt: not a InternalModel of this version .*delete it"):
        reacher.load_model("proposed", path)


# --- work thrown away, and what is said -----------------------------------------------------------------------

def test_gif_on_a_finished_run_says_how_to_get_one(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(runs, "settings", lambda args, curve=None: {"total_timesteps": args.total_timesteps})
    for run in runs.plan_runs(tmp_path, _Args(), {}):
        finished_run(run.out, [300], [0.1])
        runs.release_lock(run.out)
    capsys.readouterr()
    assert runs.plan_runs(tmp_path, _Args(gif=True), {}) == []
    assert "without a GIF; a finished run keeps no policy to draw one from: --force runs it again with --gif" in (
        capsys.readouterr().out)


# --- signals --------------------------------------------------------------------------------------------------

def test_an_interrupt_ignores_the_signals_that_follow_it_while_it_cleans_up():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(KeyboardInterrupt):
            runs.interrupt()
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN == signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGINT, before[0])
        signal.signal(signal.SIGTERM, before[1])


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "Ctrl-C twice"])
def test_a_signal_while_the_models_are_built_ends_in_one_line_and_leaves_no_tmp_file(tmp_path, how):
    argv = [sys.executable, "reacher.py", "--preset", "smoke", "--n-demos", "400", "--rewards", "proposed", "bco",
            "--run-dir", str(tmp_path)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    for line in proc.stdout:  # the demos are made: theta's fit (5 s here) is next
        if line.startswith("expert:"):
            break
    else:
        pytest.fail(f"the run ended before its demos were made: {proc.stderr.read()[-2000:]}")
    if how == "SIGTERM":
        proc.send_signal(signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGINT)
        os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("interrupted:") and "Traceback" not in err, err[-2000:]
    assert "BCO's runs keep no checkpoint: they start again" in err
    assert not list(tmp_path.rglob("*.tmp"))
