"""docs/overview.py, the across-task verdict (rliable): on a made-up set of runs whose answer is known, and on
the committed runs, whose overview.md it gives again to the byte."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("overview", ROOT / "docs" / "overview.py")
overview = importlib.util.module_from_spec(spec)
spec.loader.exec_module(overview)


def made_up_runs(folder, finals):
    """docs/runs/-like folders: each task's summary.md (doing nothing 0, the expert 10) and, for each
    curve, seeds 1 and 2 whose last evaluation scores finals[curve] (the same in every task)."""
    for task, spec in overview.TASKS.items():
        exp = folder / task
        exp.mkdir(parents=True)
        (exp / "summary.md").write_text(f"Goal: 9, 90 % of the way from doing nothing (0) to ...\n\n"
                                        f"Reference levels:\n- {spec['expert']}: 10.0000\n")
        for method, final in finals.items():
            curve = spec["hand_crafted"] if method == "hand-crafted" else method
            for seed in (1, 2):
                path = exp / curve / f"seed{seed}"
                path.mkdir(parents=True)
                (path / "metrics.csv").write_text(f"step,score\n100,0\n200,{final + seed * 0.01}\n")


def test_a_method_at_the_experts_level_everywhere_has_iqm_1_and_always_beats_one_that_does_nothing(tmp_path):
    made_up_runs(tmp_path, {"hand-crafted": 5, "proposed": 0, "contrast": 5, "gaifo": 0, "bco": 10})
    matrix, per_task = overview.normalised(tmp_path)
    assert matrix["bco"].shape == (2, 4) and np.allclose(matrix["bco"], [[1.001], [1.002]])
    result = overview.verdict(matrix, reps=100)
    assert result["iqm"]["bco"] == pytest.approx(1.0015) and result["iqm"]["proposed"] == pytest.approx(0.0015)
    assert result["poi"]["bco"] == 1.0 and result["poi"]["contrast"] == 1.0
    assert result["poi"]["gaifo"] == 0.5  # the same runs: neither is better
    assert result["iqm_ci"]["bco"][0] <= 1.0015 <= result["iqm_ci"]["bco"][1]
    profile = dict(zip(result["taus"].round(2), result["profiles"]["hand-crafted"]))
    assert profile[0.4] == 1.0 and profile[0.6] == 0.0  # every run at 0.5
    assert per_task["reacher"]["dense"] == {1: pytest.approx(0.501), 2: pytest.approx(0.502)}


def test_a_task_without_one_of_the_aggregates_seeds_is_named():
    with pytest.raises(SystemExit, match="no finished run of seed 3"):
        overview.normalised(ROOT / "docs" / "runs", seeds=(1, 2, 3))  # Mario has two


@pytest.mark.parametrize("damage", [("- expert: 10.0000", "- expert: 0.0.0"),
                                    ("doing nothing (0)", "doing nothing (0..197)")])
def test_a_summary_whose_level_is_not_a_number_is_named_in_one_line(tmp_path, damage):
    made_up_runs(tmp_path, {"hand-crafted": 5})
    summary = tmp_path / "reacher" / "summary.md"
    summary.write_text(summary.read_text().replace(*damage))
    with pytest.raises(SystemExit, match=f"error: {summary} holds no"):
        overview.levels(summary, "expert")


def test_the_committed_runs_normalise_as_their_summaries_say():
    matrix, per_task = overview.normalised(ROOT / "docs" / "runs")
    assert per_task["reacher"]["bco"][1] == pytest.approx((0.197 - 0.002197) / 0.197, abs=1e-3)
    nothing, expert = overview.levels(ROOT / "docs" / "runs" / "flappy" / "summary.md", "expert")
    runs = sorted((ROOT / "docs" / "runs" / "flappy" / "gaifo").glob("seed*/metrics.csv"))
    finals = {int(p.parent.name.removeprefix("seed")): overview.plots.read_metrics(p)["score"][-1] for p in runs}
    assert nothing < expert and len(finals) >= 2
    want = {k: pytest.approx((v - nothing) / (expert - nothing)) for k, v in finals.items()}
    assert per_task["flappy"]["gaifo"] == want
    mover = list(overview.TASKS).index("mover")
    assert matrix["gaifo"][:, mover].tolist() == [per_task["mover"]["gaifo"][k] for k in overview.SEEDS]


@pytest.mark.slow
def test_the_committed_overview_is_what_the_command_makes_of_the_committed_runs(tmp_path):
    out = subprocess.run([sys.executable, "docs/overview.py", "--out", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "overview.md").read_text() == (ROOT / "docs" / "overview.md").read_text()
    assert (tmp_path / "overview.png").stat().st_size > 20_000
