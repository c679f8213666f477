import importlib.util
import os
import sys
from pathlib import Path

# two test files run at once on two cores, and a script's torch threads busy-wait for the other's
# (benchmarks/threads.py): they sleep instead, and numpy's BLAS keeps to one thread (the scripts do the
# same), which changes no number. Read when torch and numpy load: first.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
torch.set_num_threads(1)

# mario.py's game: gym-super-mario-bros >= 9, which needs Python 3.13 (test_mario.py, test_mario_runs.py)
HAVE_GAME = sys.version_info >= (3, 13) and importlib.util.find_spec("gym_super_mario_bros") is not None
needs_game = pytest.mark.skipif(
    not HAVE_GAME, reason="gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed"
)


def gif_frames(path):
    """The number of frames of a GIF file and their size (width, height): it must be readable. Pillow
    writes a frame equal to the one before as one longer frame."""
    from PIL import Image

    with Image.open(path) as gif:
        assert gif.format == "GIF"
        return gif.n_frames, gif.size


def board_scalars(run_dir):
    """{tag: [(step, value), ...]} of a run's TensorBoard events (tensorboard/, or tensorboard.partial/ while
    it goes), read back with TensorBoard's own event reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = Path(run_dir) / "tensorboard"
    events = EventAccumulator(str(folder if folder.exists() else folder.with_name("tensorboard.partial")))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def stop_at_first_checkpoint(monkeypatch):
    """From now on, a run stops (KeyboardInterrupt) right after it has written a checkpoint.pt, as a kill
    would; returns common.save_torch as it was, to put back."""
    import common

    saved = common.save_torch

    def save_then_stop(path, obj):
        saved(path, obj)
        if Path(path).name == "checkpoint.pt":
            raise KeyboardInterrupt

    monkeypatch.setattr(common, "save_torch", save_then_stop)
    return saved


@pytest.fixture(autouse=True)
def one_torch_thread():
    """A test that calls a script's main() in this process leaves torch at one thread a core, which makes
    the small networks of the next tests several times slower here: back to one."""
    yield
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def repo_root():
    return Path(__file__).resolve().parent.parent


AS_ON_WINDOWS = '''
import multiprocessing, os, sys
sys.modules["fcntl"] = None  # `import fcntl` raises ImportError, as on Windows
if hasattr(os, "sched_getaffinity"):
    del os.sched_getaffinity
multiprocessing.get_all_start_methods = lambda: ["spawn"]
'''


def as_on_windows(tmp_path):
    """The environment of an interpreter (and of its worker processes) that starts where Linux's own modules
    are missing, as on Windows: no fcntl, no fork server, no CPU affinity call. A sitecustomize.py, which
    Python imports first, takes them away."""
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(AS_ON_WINDOWS)
    return {**os.environ, "PYTHONPATH": str(site)}


@pytest.fixture
def smoke_run(repo_root, tmp_path):
    """smoke_run(module, rewards=None, workers=1, gif=False, windows=False): `python <script>.py --preset
    smoke` in a subprocess, every curve or those `rewards` (windows: as on Windows, as_on_windows); it must
    end with exit 0. Returns the experiment folder and each curve's metrics (seed 1), for the test's own
    checks."""
    import subprocess

    import plots

    def run(module, rewards=None, workers=1, gif=False, windows=False):
        script = Path(module.__file__).name
        argv = [sys.executable, script, "--preset", "smoke", "--workers", str(workers), "--run-dir", str(tmp_path)]
        argv += (["--rewards", *rewards] if rewards else []) + (["--gif"] if gif else [])
        out = subprocess.run(argv, cwd=repo_root, capture_output=True, text=True, timeout=600,
                             env=as_on_windows(tmp_path) if windows else None)
        assert out.returncode == 0, out.stderr[-2000:]
        exp = tmp_path / f"{Path(script).stem}_smoke"
        curves = {name: plots.read_metrics(exp / name / "seed1" / "metrics.csv") for name in rewards or module.CURVES}
        for name, metrics in curves.items():  # TensorBoard has each evaluation, at the CSV's steps
            board = board_scalars(exp / name / "seed1")
            assert [step for step, _ in board["charts/score"]] == [int(s) for s in metrics["step"]], name
            assert np.allclose([v for _, v in board["charts/score"]], metrics["score"], rtol=1e-5), name
        return exp, curves

    return run


@pytest.fixture
def command(capsys):
    """command(module, *argv): `python <script>.py argv` run in this process, by the two lines of the
    script's entry point: (its exit status, what it wrote to stderr), and its stdout as command.out. No
    interpreter to start and import torch again (the quick smoke tests run each script's own entry point)."""
    import signal

    import runs

    def run(module, *argv):
        handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        code = 0
        try:
            args = runs.cli(module.Args, module.PRESETS, module.__doc__, argv=[str(a) for a in argv])
            with runs.one_line_errors(args):
                module.main(args)
        except SystemExit as exit_:  # SystemExit("error: ..."): Python prints it and exits with 1
            code = exit_.code if isinstance(exit_.code, int) or exit_.code is None else 1
            if not isinstance(exit_.code, int) and exit_.code is not None:
                print(exit_.code, file=sys.stderr)
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
        captured = capsys.readouterr()
        run.out = captured.out  # what it printed, for the tests that read it
        return code or 0, captured.err

    return run


@pytest.fixture
def assert_resumes_identically(monkeypatch, capsys):
    """check(train_run, args, reward, tmp_path): a run stopped as a kill would at the worst moment (its
    second checkpoint's replay file written, not yet the checkpoint), given again, resumes from its first
    checkpoint and ends with the metrics.csv of a run that was never stopped. stop_at=k: stopped at its
    k-th checkpoint, it resumes from the one before. model, demos: the Run's model file, its demo file (GAIfO's), where the curve reads one."""
    import common
    import plots
    import runs

    def check(train_run, args, reward, tmp_path, seed=3, stop_at=2, model=None, demos=None):
        whole = runs.Run(reward, seed, str(tmp_path / "whole"), model_file=model, demo_file=demos)
        stopped = runs.Run(reward, seed, str(tmp_path / "stopped"), model_file=model, demo_file=demos)
        train_run(args, whole)
        save_torch = common.save_torch
        checkpoints = []

        def stop_at_second_checkpoint(path, obj):
            if Path(path).name == "checkpoint.pt":
                checkpoints.append(obj["step"])
                if len(checkpoints) == stop_at:
                    raise KeyboardInterrupt
            save_torch(path, obj)

        monkeypatch.setattr(common, "save_torch", stop_at_second_checkpoint)
        with pytest.raises(KeyboardInterrupt):
            train_run(args, stopped)
        monkeypatch.setattr(common, "save_torch", save_torch)
        out = Path(stopped.out)
        assert (out / "checkpoint.pt").exists() and not (out / "metrics.csv").exists()
        logged = (out / "metrics.partial.csv").read_text().splitlines()
        assert int(float(logged[-1].split(",")[0])) > checkpoints[-2]  # rows after the checkpoint: dropped
        capsys.readouterr()
        train_run(args, stopped)
        assert f"resumed from step {checkpoints[-2]}" in capsys.readouterr().out
        assert (out / "metrics.csv").read_bytes() == (Path(whole.out) / "metrics.csv").read_bytes()
        steps = [int(s) for s in plots.read_metrics(out / "metrics.csv")["step"]]
        assert [step for step, _ in board_scalars(out)["charts/score"]] == steps  # each step once
        assert not (out / "checkpoint.pt").exists() and not (out / "replay").exists()  # finished: removed
        return checkpoints

    return check
