"""Round four of the fault cases: a result that depends only on its own files, and a damaged file that ends
in one line. Each test failed before its fix (another seed's result moved, a traceback)."""

import json
from pathlib import Path

import numpy as np
import pytest

import plots
import runs
from test_reliability import _Args, finished_run

ROOT = Path(__file__).resolve().parent.parent


def three_seeds(tmp_path, monkeypatch):
    """Seeds 1-3 of `dense`, finished at steps 100, 200, 300 with finals 0.1, 0.2, 0.3 (config.json says
    their total and evaluation interval)."""
    monkeypatch.setattr(runs, "settings", lambda args, curve=None: {"total_timesteps": args.total_timesteps,
                                                          "eval_every": args.eval_every})
    args = _Args()
    args.seeds = (1, 2, 3)
    for run in runs.plan_runs(tmp_path, args, {}):
        finished_run(run.out, [100, 200, 300], [0.5, 0.4, 0.1 * run.seed])
        runs.release_lock(run.out)
    return args


@pytest.mark.parametrize("damage", ["a middle row deleted", "a middle row repeated"])
def test_a_seed_whose_evaluations_are_not_each_there_once_is_left_out_and_moves_no_other_seed(
        tmp_path, monkeypatch, capsys, damage):
    args = three_seeds(tmp_path, monkeypatch)
    path = tmp_path / "dense" / "seed2" / "metrics.csv"
    header, first, second, third = path.read_text().splitlines()
    rows = [first, third] if damage == "a middle row deleted" else [first, second, second, third]
    path.write_text("\n".join([header, *rows]) + "\n")
    capsys.readouterr()
    steps, scores = plots.gather_runs(tmp_path, ["dense"], runs.settings(args))["dense"]
    assert steps.tolist() == [100, 200, 300]
    assert scores[:, -1].tolist() == [0.1, pytest.approx(0.3)]  # seeds 1 and 3 at their own last row
    assert "seed2: its metrics.csv does not hold each evaluation step once" in capsys.readouterr().out
    (rerun,) = runs.plan_runs(tmp_path, args, {})  # the same command runs it again
    assert rerun.seed == 2 and "seed 2: its metrics.csv does not hold each evaluation step once" in capsys.readouterr().out


def test_without_config_a_seed_of_other_steps_is_left_out_not_cut_to_the_others_length(tmp_path, capsys):
    for seed, steps in ((1, [100, 200, 300]), (2, [100, 200, 300]), (3, [100, 200])):
        finished_run(tmp_path / "dense" / f"seed{seed}", steps, [0.5, 0.4, 0.3][:len(steps)])
    steps, scores = plots.gather_runs(tmp_path, ["dense"])["dense"]
    assert steps.tolist() == [100, 200, 300] and scores[:, -1].tolist() == [0.3, 0.3]
    assert "seed3: its evaluation steps are not those of the curve's other seeds, left out" in capsys.readouterr().out


def committed_runs(tmp_path):
    """A copy of docs/runs/ to damage: every task's summary.md and runs."""
    import shutil

    shutil.copytree(ROOT / "docs" / "runs", tmp_path / "runs", ignore=shutil.ignore_patterns("*.png", "tensorboard"))
    return tmp_path / "runs"


def normalised(runs_dir):
    """docs/overview.py's reading of a runs folder (what the command does first)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("overview", ROOT / "docs" / "overview.py")
    overview = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(overview)
    return overview.normalised(runs_dir)


@pytest.mark.parametrize("damage", ["missing", "emptied", "random bytes", "no level line"])
def test_the_overview_of_a_damaged_summary_ends_in_one_line(tmp_path, damage):
    runs_dir = committed_runs(tmp_path)
    summary = runs_dir / "mover" / "summary.md"
    if damage == "missing":
        summary.unlink()
    elif damage == "emptied":
        summary.write_text("")
    elif damage == "random bytes":
        summary.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    else:
        summary.write_text("".join(line for line in summary.read_text().splitlines(True)
                                   if not line.startswith("- demonstrator")))
    with pytest.raises(SystemExit) as stop:
        normalised(runs_dir)
    assert str(stop.value.code).startswith(f"error: {summary}") and "\n" not in str(stop.value.code)


def test_the_overview_leaves_out_a_run_whose_last_row_was_removed_and_says_so(tmp_path, capsys):
    runs_dir = committed_runs(tmp_path)
    metrics = runs_dir / "reacher" / "dense" / "seed3" / "metrics.csv"
    metrics.write_text("".join(metrics.read_text().splitlines(True)[:-1]))
    matrix, per_task = normalised(runs_dir)
    config = json.loads((metrics.parent / "config.json").read_text())
    said = capsys.readouterr().out
    assert f"{metrics.parent}: its metrics.csv ends at step" in said
    assert f"not at the last evaluation ({config['total_timesteps']}), left out" in said
    assert 3 not in per_task["reacher"]["dense"] and set(per_task["reacher"]["dense"]) == {1, 2}


def test_a_finished_gaifo_run_is_made_again_when_its_demo_file_is_rewritten_at_the_same_path(tmp_path, monkeypatch,
                                                                                            capsys):
    """Round four: GAIfO and BCO read the demonstrations during the run: their content hash is in the run's
    config.json, so new states at the same path rerun them (as they retrain proposed's theta)."""
    monkeypatch.setattr(runs, "settings", lambda args, curve=None: {"total_timesteps": args.total_timesteps})
    demos = tmp_path / "d.npz"
    np.savez(demos, states=np.zeros((2, 5, 7), np.float32))
    args = _Args()
    args.rewards, args.seeds = ("gaifo",), (1,)
    (run,) = runs.plan_runs(tmp_path / "exp", args, {"gaifo": dict(demo_file=str(demos))})
    finished_run(run.out, [100, 200, 300], [0.3, 0.2, 0.1])
    runs.release_lock(run.out)
    assert runs.plan_runs(tmp_path / "exp", args, {"gaifo": dict(demo_file=str(demos))}) == []  # reused
    runs.release_lock(run.out)
    np.savez(demos, states=np.ones((2, 5, 7), np.float32))
    capsys.readouterr()
    (rerun,) = runs.plan_runs(tmp_path / "exp", args, {"gaifo": dict(demo_file=str(demos))})
    assert rerun.out == run.out and "reused" not in capsys.readouterr().out


def test_what_a_kill_left_half_written_is_removed_by_the_next_command_that_writes_there(tmp_path, monkeypatch):
    """Round four: a kill -9 while a model was saved or config.partial.json written leaves atomic_write's .tmp
    file; the next command that builds that cache file, or plans that run, removes it."""
    import common

    model = tmp_path / "cache" / "model_0123.pt"
    model.parent.mkdir()
    (model.parent / ".model_0123.ptx81k.tmp").write_bytes(b"half a model")
    runs.cached(model, lambda: common.model_file(__import__("torch").nn.Linear(2, 2), in_features=2, out_features=2))
    assert sorted(p.name for p in model.parent.iterdir() if p.suffix != ".lock") == ["model_0123.pt",
                                                                                   "model_0123.pt.code"]
    out = tmp_path / "exp" / "dense" / "seed1"
    (out / "replay").mkdir(parents=True)
    for leftover in (out / ".config.partial.jsonq2.tmp", out / "replay" / ".300.npzk3.tmp"):
        leftover.write_bytes(b"half")
    monkeypatch.setattr(runs, "settings", lambda args, curve=None: {"total_timesteps": args.total_timesteps})
    args = _Args()
    args.seeds = (1,)
    (run,) = runs.plan_runs(tmp_path / "exp", args, {})
    assert sorted(p.name for p in out.iterdir()) == ["config.partial.json", "replay"]
    assert list((out / "replay").iterdir()) == []
    runs.release_lock(run.out)
