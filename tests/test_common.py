import dataclasses
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import common
import plots
import runs


def test_the_gaussian_psi_returns_the_reward():
    e = np.array([0.0, 0.5, 100.0])
    r = common.gaussian_reward(e, sigma=0.5)  # 1 for a perfect prediction, falling towards 0
    assert r[0] == 1.0 and 0 < r[1] < 1 and r[2] < 1e-12


def test_contrast_reward_signs_on_synthetic_transitions():
    """theta and theta_0 predict x_{t+1} = a x_t (expert) and x_{t+1} = 0 (reference); the
    transitions come from either rule or from both at once (x_t = 0: nothing moves)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3))
    expert_next, still_next = 0.7 * x, np.zeros_like(x)

    def errors(x_t, x_next):
        return np.linalg.norm(x_next - 0.7 * x_t, axis=1), np.linalg.norm(x_next - 0.0 * x_t, axis=1)

    noise = 0.05 * rng.normal(size=x.shape)
    sigma2 = common.contrast_sigma2(errors(x, expert_next + noise)[0])
    only_theta = common.contrast_reward(*errors(x, expert_next + noise), sigma2)
    only_theta0 = common.contrast_reward(*errors(x, still_next + noise), sigma2)
    both = common.contrast_reward(*errors(np.zeros_like(x), still_next + noise), sigma2)
    assert only_theta.mean() > 0.5 and (only_theta > 0).mean() > 0.95
    assert only_theta0.mean() < -0.5 and (only_theta0 < 0).mean() > 0.95
    assert np.abs(both).max() < 1e-6  # the two models agree: nothing to pay
    assert np.abs(np.concatenate([only_theta, only_theta0, both])).max() <= 1.0  # bounded
    # the log-likelihood ratio has the same sign but no bound
    assert np.sign(common.log_likelihood_ratio(*errors(x, expert_next + noise), sigma2)).mean() > 0.9


def test_contrast_calibration_is_invariant_to_scaling_the_states():
    rng = np.random.default_rng(1)
    e, e0 = np.abs(rng.normal(size=200)), np.abs(rng.normal(size=200)) + 0.3
    r = common.contrast_reward(e, e0, common.contrast_sigma2(e))
    for scale in (1e-3, 250.0):  # the same transitions in other units: every error scales alike
        scaled = common.contrast_reward(scale * e, scale * e0, common.contrast_sigma2(scale * e))
        assert np.allclose(scaled, r)
    assert common.contrast_sigma2(e) == pytest.approx(np.median(e ** 2))


def test_auc_counts_ties_half():
    assert common.auc([2, 3], [0, 1]) == 1.0 and common.auc([0, 1], [2, 3]) == 0.0
    assert common.auc([0, 0], [0, 0]) == 0.5
    assert common.auc([1, 2], [1, 0]) == pytest.approx((0.5 + 1 + 1 + 1) / 4)
    table = common.ranking_table({"r": (np.ones(5), np.zeros(5), np.full(5, -1.0))}, nothing="still")
    assert "| r | 1.000 |" in table and table.rstrip().endswith("| yes |")


def test_make_windows_pads_with_first_state():
    ep = np.arange(12, dtype=np.float32).reshape(4, 3)  # 4 states -> 3 transitions
    x, y = common.make_windows([ep], window=3)
    assert x.shape == (3, 3, 3) and y.shape == (3, 3)
    assert np.array_equal(x[0], np.stack([ep[0], ep[0], ep[0]]))
    assert np.array_equal(x[2], ep[0:3]) and np.array_equal(y[2], ep[3])


def test_native_lstm_computes_what_onednn_does_and_switches_it_back_after_an_error():
    torch = common.torch
    lstm = torch.nn.LSTM(7, 32, num_layers=2, batch_first=True)
    x = torch.randn(1, 4, 7)
    with torch.no_grad():
        default = lstm(x)[0]
        with runs.native_lstm():
            assert not torch.backends.mkldnn.enabled
            native = lstm(x)[0]
        with runs.native_lstm(on=False):
            assert torch.backends.mkldnn.enabled
    assert torch.allclose(default, native, atol=1e-6)
    with pytest.raises(KeyError), runs.native_lstm():
        raise KeyError
    assert torch.backends.mkldnn.enabled


def test_fused_adam_of_fast_takes_the_same_step_to_float_rounding():
    torch = common.torch
    steps = []
    for fused in (None, True):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(9, 400), torch.nn.ReLU(), torch.nn.Linear(400, 1))
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=fused)
        for _ in range(3):
            loss = net(torch.ones(64, 9)).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        steps.append(torch.cat([p.detach().flatten() for p in net.parameters()]))
    assert torch.allclose(steps[0], steps[1], atol=1e-6)


def test_load_demos_ragged_with_lengths(tmp_path):
    states = np.arange(70, dtype=np.float32).reshape(2, 5, 7)
    common.save_npz(tmp_path / "d.npz", states=states, lengths=np.array([5, 3]))
    eps = common.load_demos(tmp_path / "d.npz", dim=7)
    assert [len(e) for e in eps] == [5, 3] and eps[0].dtype == np.float32


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_text("not a zip"), "not an .npz file"),  # not "pickled data"
    (lambda p: np.savez(p, other=np.zeros((3, 7))), "no array named 'states'"),
    (lambda p: np.savez(p, states=np.zeros((2, 5, 6))), "this experiment needs 7"),
    (lambda p: np.savez(p, states=np.full((2, 5, 7), np.nan)), "NaN"),
    (lambda p: np.savez(p, states=np.zeros((3, 1, 7))), "episode 0 has 1 steps"),
    (lambda p: np.savez(p, states=np.zeros((2, 5, 7)), lengths=np.array([5, 1])), "episode 1 has 1 steps"),
    (lambda p: np.savez(p, states=np.zeros((2, 5, 7)), lengths=np.array([5, -2])), "episode 1 has -2 steps"),
    (lambda p: np.savez(p, states=np.full((2, 5, 7), 1e300)), "beyond float32"),  # finite: not called NaN
    (lambda p: np.savez(p, states=np.array([["a"] * 7] * 3)), "dtype"),
    (lambda p: np.savez(p, states=np.array([{"x": 1}], dtype=object)), "Python objects"),
    (lambda p: np.savez(p, states=np.zeros(7)), "shape"),
    (lambda p: np.savez(p, states=np.zeros((2, 5, 7)), lengths=np.array([9, 2])), "lengths"),
    (lambda p: np.savez(p, states=np.zeros((0, 50, 7))), "no episodes in it"),
    (lambda p: zip_member(p, "states.npy", b"\x80\x04garbage, or a raw pickle"), "not a .npy array"),
    (lambda p: p.mkdir(), "a folder, not a file"),
    (lambda p: np.savez(p, states=np.zeros((20, 61, 7), "f4")), "never change within an episode"),
    (lambda p: np.savez(p, states=np.tile(np.arange(7.0), (3, 9, 1))), "never change within an episode"),
])
def test_bad_demo_files_are_refused(tmp_path, make, message):
    path = tmp_path / "bad.npz"
    make(path)
    with pytest.raises(common.DemoError, match=message):
        common.load_demos(path, dim=7)


def zip_member(path, name, data):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(name, data)


def test_videos_whose_frames_never_change_are_refused_in_one_line(tmp_path):
    frames = np.zeros((2, 10, 64, 64, 3), np.uint8)
    np.savez(tmp_path / "still.npz", frames=frames + 30)
    with pytest.raises(common.DemoError, match="still.npz: the frames never change within an episode"):
        common.load_videos(tmp_path / "still.npz")
    frames[1, 5:] = 200  # one video in which something moves: usable
    np.savez(tmp_path / "moving.npz", frames=frames)
    assert len(common.load_videos(tmp_path / "moving.npz")) == 2


def test_zero_videos_are_refused_in_one_line(tmp_path):
    np.savez(tmp_path / "videos.npz", frames=np.zeros((0, 10, 64, 64, 3), np.uint8))
    with pytest.raises(common.DemoError, match="no videos in it"):
        common.load_videos(tmp_path / "videos.npz")


def test_a_model_whose_loss_is_not_finite_stops_in_one_line():
    x = np.full((8, 1, 3), 3e38, np.float32)  # finite float32 states, too large for any arithmetic
    model = torch.nn.Linear(3, 3)
    with pytest.raises(common.DemoError, match="training loss is (nan|inf), not a number"):
        common.fit_model("theta", model, {}, x[:, 0], x[:, 0], epochs=1)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    def failing(tmp):
        open(tmp, "w").write("half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        common.atomic_write(tmp_path / "f.txt", failing)
    assert list(tmp_path.iterdir()) == []


def test_what_a_killed_writer_left_half_written_goes_at_the_next_command_and_a_live_ones_stays(tmp_path):
    """A kill -9 while figure.png (or a cache file) was written leaves atomic_write's .tmp: the next write of
    that file, the next command's experiment folder and the next cache look remove it, never the .tmp of a
    writer that still runs."""
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    exp = tmp_path / "runs" / "reacher_smoke"
    for folder, name in ((exp, "figure.png"), (tmp_path / "runs" / "cache" / "reacher", "demos_1.npz")):
        folder.mkdir(parents=True)
        stale = [folder / f".{name}.{gone}-pab12cd.tmp", folder / f".{name}x1y2z3w4.tmp"]  # killed; an old name
        alive = folder / f".{name}.{os.getpid()}-pef34gh.tmp"
        for path in (*stale, alive):
            path.write_bytes(b"half")
        if folder == exp:
            args = SimpleNamespace(job=SimpleNamespace(run_dir=str(tmp_path / "runs"), plot_only=False),
                                   exp_name="reacher_smoke")
            runs.experiment_dir(args, "reacher.py")
        else:
            runs.cached(folder / "other.npz", lambda: dict(x=np.zeros(2)))
        assert not any(path.exists() for path in stale) and alive.exists()
        stale[0].write_bytes(b"half")
        common.atomic_write(folder / name, lambda tmp: Path(tmp).write_bytes(b"whole"))
        assert not stale[0].exists() and alive.exists() and (folder / name).read_bytes() == b"whole"


def test_mean_ci():
    mean, ci = plots.mean_ci([[1.0], [2.0], [3.0]])
    assert mean[0] == 2.0 and np.isclose(ci[0], 4.303 * 1.0 / np.sqrt(3), rtol=1e-4)  # t(0.975, 2) = 4.303
    assert plots.mean_ci([[5.0, 6.0]])[1].tolist() == [0.0, 0.0]


def test_unfinished_runs_are_not_gathered(tmp_path):
    log = runs.MetricsLog(tmp_path / "dense" / "seed1", ["step", "score"])
    log.log(step=10, score=0.5)
    assert plots.gather_runs(tmp_path, ["dense"]) == {}  # interrupted: only metrics.partial.csv
    log.finish()
    steps, scores = plots.gather_runs(tmp_path, ["dense"])["dense"]
    assert steps.tolist() == [10] and scores.tolist() == [[0.5]]


@dataclasses.dataclass
class _PlanArgs:
    rewards: tuple = ("proposed",)
    seeds: tuple = (1,)
    learning_rate: float = 0.1
    job: runs.RunOptions = dataclasses.field(default_factory=runs.RunOptions)


def finish(run):
    log = runs.MetricsLog(run.out, ["step", "score"])
    log.log(step=0, score=1.0)
    log.finish()


def test_a_finished_run_is_reused_whatever_path_names_its_model_and_redone_when_a_setting_changes(tmp_path):
    model = Path("cache") / "model_0123abcd.pt"

    def plan(model, sigma, args=_PlanArgs()):
        return runs.plan_runs(tmp_path / "exp", args, {"proposed": dict(model_file=model, sigma=sigma)})

    first = plan(model, 0.5)
    out = str(tmp_path / "exp" / "proposed" / "seed1")
    assert first == [runs.Run("proposed", 1, out, model, sigma=0.5)]
    finish(first[0])
    # the same run, its model named by an absolute path (another --run-dir spelling): reused
    assert plan(tmp_path / model, 0.5) == []
    assert len(plan(model, 0.7)) == 1  # a changed calibration constant reruns
    finish(first[0])  # that run finished too
    assert len(plan(model, 0.7, _PlanArgs(learning_rate=0.2))) == 1


def test_a_second_script_given_the_same_exp_dir_is_refused_and_changes_nothing(tmp_path):
    import mover
    import reacher

    here = runs.RunOptions(run_dir=str(tmp_path))
    first = reacher.Args(exp_name="check", job=here)
    exp = runs.experiment_dir(first, "reacher.py")
    assert exp == tmp_path / "check" and (exp / "script.txt").read_text() == "reacher.py"
    (exp / "reward_analysis.md").write_text("reacher's")
    for job in (here, dataclasses.replace(here, plot_only=True)):
        second = mover.Args(exp_name="check", job=job)
        with pytest.raises(SystemExit, match=f"error: {exp} holds the runs of reacher.py: give mover.py "
                                             "another --exp-name"):
            runs.experiment_dir(second, "mover.py")
    assert sorted(p.name for p in exp.iterdir()) == ["reward_analysis.md", "script.txt"]
    assert runs.experiment_dir(first, "reacher.py") == exp  # its own script's again
    (exp / "script.txt").write_bytes(bytes(range(128, 256)))  # damaged: it names no script
    assert runs.experiment_dir(first, "reacher.py") == exp and (exp / "script.txt").read_text() == "reacher.py"
    assert runs.experiment_dir(mover.Args(exp_name="other", job=here), "mover.py") == tmp_path / "other"


def test_a_result_made_by_other_code_is_never_handed_back_without_a_word(tmp_path, capsys, monkeypatch):
    """A student's first edit: the script's reward line changed, the same command given. The finished run was
    made by other code: it runs again, in a line. A cached model is reused (its settings are the same and
    Mario's theta' takes 40 minutes), in a line that says so; comments and layout are not code."""
    import importlib

    script = tmp_path / "edited_script.py"
    source = ("import dataclasses\nimport runs\n\n@dataclasses.dataclass\nclass Args:\n"
              "    rewards: tuple = ('dense',)\n    seeds: tuple = (1,)\n"
              "    job: runs.RunOptions = dataclasses.field(default_factory=runs.RunOptions)\n\n"
              "def build():\n    return dict(states=runs.np.arange(5.0))\n\n"
              "def reward(distance):\n    return -distance\n")
    monkeypatch.syspath_prepend(str(tmp_path))

    def edited(text):
        script.write_text(text)
        os.utime(script, ns=(os.stat(script).st_mtime_ns + 10 ** 9,) * 2)  # as an editor saves it, later
        importlib.invalidate_caches()
        return importlib.reload(sys.modules["edited_script"]) if "edited_script" in sys.modules else \
            importlib.import_module("edited_script")

    module = edited(source)
    (run,) = runs.plan_runs(tmp_path / "exp", module.Args(), {})
    finish(run)
    cache = runs.cached(tmp_path / "cache" / "demos.npz", module.build)
    module = edited(source.replace("# nothing", "") + "# a comment, and a blank line\n\n")
    assert runs.plan_runs(tmp_path / "exp", module.Args(), {}) == []  # not code: reused
    runs.cached(cache, module.build)
    assert "other code" not in capsys.readouterr().out
    module = edited(source.replace("return -distance", "return -2.0 * distance"))
    assert len(runs.plan_runs(tmp_path / "exp", module.Args(), {})) == 1
    assert "dense seed 1: finished earlier with the same settings by other code" in capsys.readouterr().out
    runs.cached(cache, module.build)
    assert "demos.npz: made by other code than this edited_script.py" in capsys.readouterr().out


def test_a_folder_whose_script_txt_a_person_edited_is_never_handed_to_another_script(tmp_path):
    """script.txt with a newline after the name still names its script; one that names none leaves the folder
    to the script whose runs (their config.json) are in it, and another script is refused, the runs kept."""
    import mover
    import reacher

    here = runs.RunOptions(run_dir=str(tmp_path))
    exp = runs.experiment_dir(mover.Args(exp_name="shared", job=here), "mover.py")
    run = exp / "dense" / "seed1"
    run.mkdir(parents=True)
    config = dict(runs.settings(mover.Args(), "dense"), reward="dense", seed=1, model="", calibration={})
    (run / "config.json").write_text(json.dumps(config))
    for text in ("mover.py\n", "the mover's runs", ""):
        (exp / "script.txt").write_text(text)
        with pytest.raises(SystemExit, match=f"error: {exp} holds the runs of (mover.py|another script)"):
            runs.experiment_dir(reacher.Args(exp_name="shared", job=here), "reacher.py")
        assert (exp / "script.txt").read_text() == text and json.loads((run / "config.json").read_text()) == config
        assert runs.experiment_dir(mover.Args(exp_name="shared", job=here), "mover.py") == exp
    assert (exp / "script.txt").read_text() in ("mover.py", "mover.py\n")


def test_a_rerun_keeps_the_old_result_until_it_finishes_and_a_running_run_is_skipped(tmp_path, capsys):
    """An interrupted rerun (a changed setting, --force) leaves the previous finished result whole, and a
    second command planning a run that the first one holds skips it with one line."""
    model = Path("cache") / "model_0123abcd.pt"
    (run,) = runs.plan_runs(tmp_path / "exp", _PlanArgs(), {"proposed": dict(model_file=model)})
    log = runs.MetricsLog(run.out, ["step", "score", "sps"])
    log.log(step=1, score=0.5, sps=100.0)
    log.finish()
    out = Path(run.out)
    assert (out / "metrics.csv").read_text() == "step,score\n1,0.5\n" and (out / "timing.csv").exists()
    first_config = (out / "config.json").read_text()
    # this process holds the run's lock: a second command (another process) skips it
    other = subprocess.run([sys.executable, "-c", PLAN_AGAIN, str(tmp_path / "exp")], capture_output=True,
                           text=True, cwd=Path(__file__).parent.parent, timeout=60)
    assert other.returncode == 0 and "another command is running it now" in other.stdout, other.stderr
    runs.release_lock(out)  # the first command ends
    changed = _PlanArgs(learning_rate=0.2)
    (rerun,) = runs.plan_runs(tmp_path / "exp", changed, {"proposed": dict(model_file=model)})
    runs.MetricsLog(rerun.out, ["step", "score", "sps"]).log(step=1, score=0.9, sps=1.0)  # then Ctrl-C
    assert (out / "metrics.csv").read_text() == "step,score\n1,0.5\n"  # the old result, whole
    assert (out / "config.json").read_text() == first_config
    capsys.readouterr()
    wanted = runs.settings(changed)
    assert plots.gather_runs(tmp_path / "exp", ["proposed"], wanted) == {}  # not plotted as the new one
    assert "made with other settings (learning_rate)" in capsys.readouterr().out
    runs.release_lock(out)


PLAN_AGAIN = """
import sys
from pathlib import Path
import runs
from tests.test_common import _PlanArgs
model = Path("cache") / "model_0123abcd.pt"
planned = runs.plan_runs(sys.argv[1], _PlanArgs(), {"proposed": dict(model_file=model)})
assert planned == []
"""


SCRIPTS = ("reacher", "mover", "flappy", "mario")


@pytest.mark.parametrize("script", SCRIPTS)
def test_gaifos_penalty_weight_is_in_gaifos_config_alone(script):
    """An option only GAIfO reads (Args.curve_options) changes GAIfO's config.json, not another curve's:
    a new weight reruns GAIfO's runs and leaves the others finished."""
    module = __import__(script)
    args = module.Args()
    changed = dataclasses.replace(args, gaifo_gp=args.gaifo_gp + 1)
    assert runs.settings(args, "gaifo")["gaifo_gp"] == args.gaifo_gp
    assert runs.settings(changed, "gaifo") != runs.settings(args, "gaifo")
    assert "gaifo_gp" not in runs.settings(args, "proposed") and "gaifo_gp" not in runs.settings(args)
    assert runs.settings(changed, "proposed") == runs.settings(args, "proposed")


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_preset_starts_from_its_settings_and_a_flag_overrides_them(script, tmp_path):
    module = __import__(script)
    assert set(module.PRESETS) == set(runs.PRESET_NAMES)
    figure = runs.cli(module.Args, module.PRESETS, module.__doc__, [])
    assert figure == module.Args() and figure.exp_name == script  # `python reacher.py`: the figure's settings
    assert runs.settings(figure) == runs.settings(module.Args())  # no new key in config.json
    for name in ("smoke", "lab", "paper"):
        args = runs.cli(module.Args, module.PRESETS, module.__doc__, ["--preset", name])
        assert args.exp_name == f"{script}_{name}" and args.preset == name
        for key, value in module.PRESETS[name].items():
            assert getattr(args, key) == value, (name, key)
    lab = module.PRESETS["lab"]
    args = runs.cli(module.Args, module.PRESETS, module.__doc__, ["--preset", "lab", "--total-timesteps",
                                                           str(lab["total_timesteps"] * 2), "--exp-name", "mine"])
    assert args.total_timesteps == lab["total_timesteps"] * 2 and args.exp_name == "mine"
    assert args.rewards == lab["rewards"]  # the preset's other settings stay
    assert runs.settings(args) == runs.settings(dataclasses.replace(args, preset="default"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_an_episode_of_one_step_is_refused_before_any_work(script, command, tmp_path):
    """Round four: refused at parse time in every script, not after demos of one step were made and cached."""
    module = __import__(script)
    with pytest.raises(ValueError, match="--episode-len must be at least 2"):
        module.Args(episode_len=1)
    code, err = command(module, "--preset", "smoke", "--episode-len", "1", "--run-dir", tmp_path)
    assert code == 2 and "--episode-len must be at least 2" in err  # the one line of the command line
    assert list(tmp_path.iterdir()) == []  # and nothing made


def test_an_unknown_preset_is_refused_in_one_line(command, tmp_path):
    import reacher

    code, err = command(reacher, "--preset", "huge", "--run-dir", tmp_path)
    assert code == 2 and "Traceback" not in err
    assert err.strip() == "error: --preset huge: choose one of smoke, lab, default, paper"
    assert not any(tmp_path.iterdir())


def test_one_seed_has_no_interval_in_the_summary(tmp_path):
    runs = {"dense": (np.array([1, 2]), np.array([[0.2, 0.05]])),
            "sparse": (np.array([1, 2]), np.array([[0.2, 0.1], [0.3, 0.2], [0.1, 0.15]]))}
    text = plots.plot_and_summarise(tmp_path, runs, {}, {}, "distance", "title", lower_is_better=True)
    assert "| dense | 0.0500 ± — | 1 | 0.05 |" in text
    assert "| sparse | 0.1500 ± 0.1242 | 3 |" in text


def test_a_finished_run_removes_its_checkpoint_with_what_a_kill_left_half_written(tmp_path):
    """A kill while replay/<n>.npz or checkpoint.pt was written leaves atomic_write's .tmp file: the run's
    end (and --force) must still remove the checkpoint, not stop with "Directory not empty"."""
    out = tmp_path / "run"
    log = runs.MetricsLog(out, ["step", "score"])
    common.save_npz(out / "replay" / "100.npz", slots=np.arange(3))
    (out / "replay" / ".200.npzk3j2.tmp").write_bytes(b"half")
    common.save_torch(out / "checkpoint.pt", {"step": 100})
    (out / ".checkpoint.ptq81x.tmp").write_bytes(b"")
    log.log(step=1, score=0.5)
    log.finish()
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv", "tensorboard", "timing.csv"]


@pytest.mark.parametrize("clean_up", ["folder removed", "folder made anew", "rows removed"])
def test_a_run_whose_folder_is_removed_while_it_goes_stops_in_one_line(tmp_path, clean_up):
    import shutil

    out = tmp_path / "run"
    log = runs.MetricsLog(out, ["step", "score"])
    log.log(step=1, score=0.5)
    if clean_up == "rows removed":
        (out / "metrics.partial.csv").unlink()
    else:
        shutil.rmtree(out)
        if clean_up == "folder made anew":
            out.mkdir()
    with pytest.raises(OSError, match="was removed while the run went"):
        log.log(step=2, score=0.6)
    with pytest.raises(OSError, match="was removed while the run went"):
        log.finish()
    assert not (out / "metrics.csv").exists()


def test_the_lock_of_a_running_run_is_not_a_file_a_clean_up_can_remove(tmp_path):
    (run,) = runs.plan_runs(tmp_path / "exp", _PlanArgs(), {})
    for path in Path(run.out).iterdir():  # a user cleaning up while the run goes
        path.unlink()
    code = f"""
import sys; sys.path.insert(0, {str(Path(runs.__file__).parent)!r})
import plots
import runs
from test_common import _PlanArgs
print(len(runs.plan_runs({str(tmp_path / "exp")!r}, _PlanArgs(), {{}})))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parent)
    assert out.stdout.split()[-1] == "0" and "another command is running it now" in out.stdout
    runs.release_lock(run.out)


@pytest.mark.parametrize("suffix", [".pt", ".npz"])
@pytest.mark.parametrize("damage", [b"", b"\x80\x04 garbage", "cut short"])
def test_a_damaged_cache_file_is_made_again_in_one_line(tmp_path, capsys, suffix, damage):
    builds = []

    def build():
        builds.append(1)
        if suffix == ".npz":
            return dict(states=np.arange(10_000.0))
        return common.model_file(torch.nn.Linear(30, 30), in_dim=30)

    path = runs.cached(tmp_path / f"model{suffix}", build)
    whole = path.read_bytes()
    path.write_bytes(whole[:len(whole) // 2] if damage == "cut short" else damage)
    assert runs.cached(path, build) == path and len(builds) == 2
    assert capsys.readouterr().out.strip().endswith("a damaged cache file (it does not read), made again")
    assert path.read_bytes() == whole or suffix == ".pt"  # torch.save's zip records differ by nothing else
    assert runs.cached(path, build) == path and len(builds) == 2  # whole now: kept


@pytest.mark.parametrize("damage", ["object array", "a byte changed"])
def test_a_cached_npz_that_reads_but_is_not_whole_is_made_again(tmp_path, capsys, damage):
    """Its zip directory reads, but a member is a pickle, or its data no longer matches its checksum."""
    builds = []

    def build():
        builds.append(1)
        return dict(states=np.arange(10_000.0))

    path = tmp_path / "demos.npz"
    if damage == "object array":
        np.savez(path, states=np.array([{"a": 1}], dtype=object))
    else:
        whole = bytearray(runs.cached(path, build).read_bytes())
        whole[len(whole) // 2] ^= 0xFF  # in the compressed array, far from the zip's directory at the end
        path.write_bytes(bytes(whole))
    runs.cached(path, build)
    assert "a damaged cache file (it does not read), made again" in capsys.readouterr().out
    assert len(builds) == (1 if damage == "object array" else 2)
    with np.load(path, allow_pickle=False) as data:
        assert np.array_equal(data["states"], np.arange(10_000.0))


def test_a_full_disk_names_the_file_in_one_line(tmp_path, monkeypatch):
    def full(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match=r"checkpoint.pt: could not be written \(RuntimeError: .*is the disk full"):
        common.save_torch(tmp_path / "checkpoint.pt", {"step": 1})
    assert list(tmp_path.iterdir()) == []  # no half file, no temporary one

    def no_space(tmp):
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="metrics.csv: could not be written .*No space left on device"):
        common.atomic_write(tmp_path / "metrics.csv", no_space)


@pytest.mark.slow  # three interpreters that import torch
@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this system")
def test_the_cpu_count_is_the_cpus_this_process_may_use(repo_root):
    """Pinned to one CPU (a container, taskset, a cluster job), a script counts one: its default --workers
    and its model fits' threads; SLURM's --cpus-per-task counts too."""
    code = """
import os, sys
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
sys.path.insert(0, ".")
import torch, mover, runs
torch.set_num_threads(runs.cpus())  # as mover's main
print(runs.cpus(), mover.Args().job.workers, torch.get_num_threads())
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=repo_root, capture_output=True, text=True)
    assert out.stdout.split() == ["1", "1", "1"], out.stderr[-1000:]
    env = dict(os.environ, SLURM_CPUS_PER_TASK="1")
    out = subprocess.run([sys.executable, "-c", "import runs; print(runs.cpus())"], cwd=repo_root, env=env,
                         capture_output=True, text=True)
    assert out.stdout.split() == ["1"], out.stderr[-1000:]


def test_a_finished_run_reused_drops_what_a_stopped_rerun_with_force_left(tmp_path):
    """--force reruns a finished run; stopped, it leaves a checkpoint and partial rows; the command
    without --force keeps the finished result, and those files go (they stayed for good before)."""
    def plan(force=False):
        args = _PlanArgs(job=runs.RunOptions(force=force))
        return runs.plan_runs(tmp_path / "exp", args, {})

    (run,) = plan()
    finish(run)
    (rerun,) = plan(force=True)
    out = Path(rerun.out)
    runs.MetricsLog(out, ["step", "score"]).log(step=0, score=2.0)
    runs.save_checkpoint(out, 0, {"net": torch.nn.Linear(2, 2)}, {})
    assert (out / "checkpoint.pt").exists() and (out / "config.partial.json").exists()
    assert plan() == []  # reused
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "metrics.csv", "tensorboard", "timing.csv"]
    assert plots.read_metrics(out / "metrics.csv")["score"].tolist() == [1.0]


@pytest.mark.parametrize("force", [False, True])
def test_ctrl_c_says_how_the_runs_resume(monkeypatch, force):
    import reacher

    def interrupted(args):
        raise KeyboardInterrupt

    argv = ["--rewards", "dense"] + (["--force"] if force else [])
    monkeypatch.setattr(runs.signal, "signal", lambda *a: None)  # pytest's own SIGINT handler stays
    monkeypatch.setattr(sys.stdout, "reconfigure", lambda **kw: None, raising=False)
    args = runs.cli(reacher.Args, reacher.PRESETS, reacher.__doc__, argv)
    with pytest.raises(SystemExit) as stop, runs.one_line_errors(args):
        interrupted(args)
    message = str(stop.value.code)
    assert message.startswith("interrupted: finished runs are kept")
    assert ("without --force" in message) == force


def test_the_state_only_table_finds_the_first_step_at_the_goal():
    steps = np.array([1000, 2000, 3000])
    runs = {"dense": (steps, np.array([[0.2, 0.5, 0.8], [0.2, 0.6, 1.0]])),  # final mean 0.9
            "a": (steps, np.array([[0.1, 0.85, 0.9], [0.9, 0.9, 0.9]])),
            "b": (steps, np.array([[0.0, 0.1, 0.2], [0.0, 0.9, 0.0]]))}
    text = plots.state_only_table(runs, {"a": "method a"}, "dense", ["a", "b", "missing"], 0.0, False, 0.9)
    rows = {r.split(" | ")[0].strip("| "): r for r in text.splitlines() if r.startswith("| ")}
    assert "Goal: 0.81" in text and "missing" not in rows
    assert "| 2000, 1000 | 1500 ± " in rows["method a"]  # each seed's first step at >= 0.81
    assert "| never, 2000 | 1 of 2 seeds get there |" in rows["b"]  # a seed that gets there and leaves counts
    # lower is better: the goal lies below doing nothing's score
    low = {"dense": (steps, np.array([[0.2, 0.1, 0.0]])), "a": (steps, np.array([[0.3, 0.05, 0.2]]))}
    assert "| 2000 | —" in plots.state_only_table(low, {}, "dense", ["a"], 0.2, True, 0.5)


def test_a_runs_tensorboard_events_hold_its_rows_and_a_resume_writes_no_step_twice(tmp_path):
    """MetricsLog writes each row to TensorBoard (CleanRL's tags) beside the CSV; a resumed run (rows kept
    up to its checkpoint's step) rewrites its events from those rows, so no step is there twice or lost."""
    from conftest import board_scalars

    columns = ["step", "score", "critic_loss", "train_return", "sps"]
    log = runs.MetricsLog(tmp_path, columns)
    for step in (100, 200, 300):
        log.log(step=step, score=step / 1000, critic_loss=1.0 / step, train_return=float("nan"), sps=50.0)
    board = board_scalars(tmp_path)
    assert [s for s, _ in board["charts/score"]] == [100, 200, 300]
    assert board["losses/critic_loss"][0][1] == pytest.approx(0.01) and "charts/episodic_return" not in board
    assert [s for s, _ in board["charts/SPS"]] == [100, 200, 300]
    resumed = runs.MetricsLog(tmp_path, columns, resume_step=200)  # the run stopped after row 300
    resumed.log(step=300, score=0.5, critic_loss=0.1, train_return=2.0, sps=40.0)
    resumed.finish()
    board = board_scalars(tmp_path)
    assert board["charts/score"] == [(100, pytest.approx(0.1)), (200, pytest.approx(0.2)), (300, 0.5)]
    assert [s for s, _ in board["charts/episodic_return"]] == [300]
    assert list(plots.read_metrics(tmp_path / "metrics.csv")["step"]) == [100, 200, 300]


class _Crashes(gym.Env):
    """A 3-number state that counts the steps; the episode ends (terminated) at step `end`."""

    observation_space = gym.spaces.Box(-10, 10, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, end):
        self.end = end

    def reset(self, seed=None, options=None):
        self.t = 0
        return np.ones(3, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(3, 1.0 + self.t, np.float32), 1.0, self.t == self.end, False, {"t": self.t}


@pytest.mark.parametrize("end", [3, 10])
def test_an_early_end_leads_to_the_absorbing_state_once_and_a_time_limit_cuts_as_before(end):
    """DAC's absorbing state: the crash at step 3 leads to s_a (all zeros, not done), one more step from
    s_a to s_a, then the cut (truncated, so bootstrapped); an episode that reaches its time limit (5
    steps) without a crash is cut there, untouched."""
    env = common.AbsorbingState(gym.wrappers.TimeLimit(_Crashes(end), 5))
    steps = []
    for _ in range(2):  # a second episode after reset goes the same way
        env.reset()
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(0)
            steps.append((obs.tolist(), terminated, truncated))
            done = terminated or truncated
    zero = [0.0] * 3
    if end == 3:
        episode = [([2.0] * 3, False, False), ([3.0] * 3, False, False), (zero, False, False), (zero, False, True)]
    else:
        episode = [([1.0 + t] * 3, False, t == 5) for t in range(1, 6)]
    assert steps == episode * 2


def test_the_experts_episodes_that_end_early_get_both_absorbing_transitions():
    expert = (torch.arange(6.0).view(3, 2), torch.arange(6.0, 12.0).view(3, 2))
    ends = torch.tensor([[5.0, 5.0]])
    first, second = common.with_absorbing(expert, ends, lambda s, s_next: (s, s_next))
    assert first.tolist() == [*expert[0].tolist(), [5.0, 5.0], [0.0, 0.0]]
    assert second.tolist() == [*expert[1].tolist(), [0.0, 0.0], [0.0, 0.0]]
    assert common.with_absorbing(expert, torch.zeros(0, 2), lambda s, s_next: (s, s_next)) is expert


def test_a_gaifo_update_reports_the_discriminators_accuracy_on_its_batch():
    """D's accuracy (expert called expert, agent called agent) of the batch of its last step: a D that
    separates the two sets of points at once scores about 1 on both, a blind start about 0.5 together."""
    common.seed_everything(0)
    d = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1), torch.nn.Flatten(0))
    expert = (torch.randn(256, 2) + 3,)
    gaifo = common.GAIfO(d, expert, gp_weight=0.0)
    assert torch.isnan(gaifo.accuracy).all()
    rng = np.random.default_rng(0)
    for _ in range(300):
        gaifo.update((torch.randn(64, 2) - 3,), rng)
    assert gaifo.accuracy.tolist() == [1.0, 1.0] and gaifo.columns == ("d_expert_acc", "d_agent_acc")
