"""How the (reward, seed) runs of a figure are run; the four scripts share it, and none of it is the method.

In the order a script uses it: the command line (tyro) and a Run; the device and the LSTM kernel; the
hashes that name cached files; planning the runs (a folder and a lock each), metrics and checkpoints to
resume from, running them in parallel processes here or as a SLURM job array; the GIF, the reward maps,
the figure and its summary.
"""

import contextlib
import csv
import ctypes
import dataclasses
import hashlib
import importlib
import json
import math
import multiprocessing as mp
import os
import shlex
import shutil
import signal
import sys
import time
import traceback
import warnings
import zipfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from queue import Empty
from typing import Annotated, Literal, get_args

import numpy as np
import torch
import tyro
from tqdm import tqdm

import common

try:  # Linux and macOS; Windows has neither (_lock and init_worker say what it does instead)
    import fcntl
    import multiprocessing.forkserver  # noqa: F401 (mp.forkserver, init_worker)
except ImportError:
    fcntl = None


# ---------------------------------------------------------------------------
# Command line: each script's `Args` dataclass, parsed by tyro (CleanRL's convention), and a Run
# ---------------------------------------------------------------------------
Preset = Literal["smoke", "lab", "default", "paper"]
PRESET_NAMES = get_args(Preset)


def preset_args(cls, presets, name):
    """The Args a preset starts from: the script's defaults with that preset's settings in place (README,
    "Presets"); every preset but `default` writes to its own experiment folder, <exp-name>_<preset>."""
    changes = presets[name]
    if name != "default":
        changes = {"exp_name": f"{cls.exp_name}_{name}", **changes}
    return cls(preset=name, **changes)


def preset_in(argv):
    """The value of --preset in a command line (the last one given), or 'default'."""
    name = "default"
    for i, word in enumerate(argv):
        if word == "--preset" and i + 1 < len(argv):
            name = argv[i + 1]
        elif word.startswith("--preset="):
            name = word.split("=", 1)[1]
    return name


def parse_args(cls, presets, argv):
    """Args from a command line, starting from the settings of its --preset: any other flag overrides them."""
    description = (sys.modules[cls.__module__].__doc__ or "").strip().splitlines()[0]
    name = preset_in(argv)
    if name not in PRESET_NAMES:  # the default is built from it before tyro reads the line
        print(f"error: --preset {name}: choose one of {', '.join(PRESET_NAMES)}", file=sys.stderr)
        raise SystemExit(2)
    default = preset_args(cls, presets, name)
    return tyro.cli(cls, args=argv, default=default, description=description)  # a bad value: exit 2


def run_main(cls, main, presets):
    """`python script.py ...`: parse Args (with --preset), run main; a bad demo file or Ctrl-C ends in
    one line."""
    args = parse_args(cls, presets, sys.argv[1:])
    sys.stdout.reconfigure(line_buffering=True)  # `python script.py > log`: each status line when printed
    # Ctrl-C and `kill` stop the command as one interrupt in every phase (a job started in the background of a
    # shell inherits SIGINT ignored: `kill -INT` must still stop it)
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    try:
        main(args)
    except (common.DemoError, OSError) as err:  # a bad file, or a folder that cannot be written
        raise SystemExit(f"error: {err}") from None
    except MemoryError as err:
        message = f"out of memory ({err}): a smaller --buffer-size, or fewer --workers?"
        raise SystemExit(f"error: {message}") from None
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C: no traceback from the exit itself
        restart = " (BCO's runs keep no checkpoint: they start again)" if "bco" in args.rewards else ""
        if args.job.force:  # --force starts every run anew: given again, it would not resume them
            raise SystemExit("interrupted: finished runs are kept; given again without --force, the command "
                             "resumes the others from their checkpoints (a run that had finished before "
                             "keeps that result), with --force it starts them anew") from None
        raise SystemExit("interrupted: finished runs are kept; the same command resumes the others from "
                         f"their checkpoints{restart}") from None


def _float_options(options, prefix=""):
    """(flag, value) of every float option of an Args, its run options and their SLURM options."""
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        if dataclasses.is_dataclass(value):
            yield from _float_options(value, prefix + ("" if f.name == "job" else f.name + "."))
        elif isinstance(value, float):
            yield prefix + f.name.replace("_", "-"), value


def check_args(args, curves):
    """The checks of the options every script has, for Args.__post_init__: 'all' becomes every curve,
    repeated curves and seeds count once, and bad values raise ValueError."""
    args.rewards = tuple(curves) if "all" in args.rewards else tuple(dict.fromkeys(args.rewards))
    args.seeds = tuple(dict.fromkeys(args.seeds))
    if not args.rewards or not args.seeds:
        raise ValueError("--rewards and --seeds need at least one value each")
    if not 0 <= min(args.seeds) <= max(args.seeds) < 2 ** 32:
        raise ValueError("--seeds must be integers from 0 to 2^32 - 1 (numpy's seed range)")
    for name in ("total_timesteps", "episode_len", "batch_size", "buffer_size", "eval_every",
                 "eval_episodes"):
        if getattr(args, name, 1) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1")
    if args.job.workers < 1:
        raise ValueError("--workers must be at least 1")
    for flag, value in _float_options(args):  # nan and inf pass every comparison check below: refused here
        if not math.isfinite(value):
            raise ValueError(f"--{flag} must be a finite number, got {value}")
    for name in ("learning_rate", "actor_lr", "critic_lr", "tau"):
        if not getattr(args, name, 1) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive")
    if getattr(args, "tau", 1) > 1:
        raise ValueError("--tau must be at most 1 (the fraction of the way to the network each update)")
    for name in ("action_cost", "ou_theta", "ou_sigma"):
        if getattr(args, name, 0) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 0")
    if args.eval_every > args.total_timesteps:
        raise ValueError(f"--eval-every ({args.eval_every}) must be at most --total-timesteps "
                         f"({args.total_timesteps}): a run is scored at each evaluation")
    if not 0 <= getattr(args, "gamma", 0) < 1:
        raise ValueError("--gamma must be in [0, 1)")
    if args.demos and not Path(args.demos).is_file():
        what = "a folder: give one file in it" if Path(args.demos).is_dir() else "no such file"
        raise ValueError(f"--demos {args.demos}: {what}")
    if args.exp_name in ("", ".", "..", "cache") or Path(args.exp_name).name != args.exp_name:
        raise ValueError(f"--exp-name {args.exp_name!r}: one folder name inside --run-dir (no '/', not "
                         "'..' or 'cache', where the demos and models are kept)")
    if args.job.device == "cuda" and not torch.cuda.is_available() and args.job.launcher == "local":
        raise ValueError("--device cuda: no CUDA device is available here (use --device cpu)")
    if args.job.wait and args.job.launcher != "slurm":
        raise ValueError("--wait waits for SLURM jobs: give it with --launcher slurm")
    for name in ("time", "cpus", "parallel"):  # cpus may be None (one CPU), never 0
        if getattr(args.job.slurm, name) is not None and getattr(args.job.slurm, name) < 1:
            raise ValueError(f"--slurm.{name} must be at least 1")
    if args.job.slurm.gpus < 0 or args.job.slurm.mem_gb <= 0:
        raise ValueError("--slurm.gpus must be at least 0 and --slurm.mem-gb positive")
    run_dir = Path(args.job.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--run-dir {run_dir}: a file, not a folder")
    existing = next(p for p in [run_dir, *run_dir.absolute().parents] if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--run-dir {run_dir}: {existing} is not a folder that can be written to")


@dataclasses.dataclass(frozen=True)
class Run:
    """One (reward, seed) training run: where it writes, and what its reward reads, fixed before RL: the
    model's file (theta's, behaviour cloning's policy, or the demonstrations that GAIfO and BCO learn from),
    the contrast curve's theta_0 file (reference_file), and the constants of psi measured from data (c,
    sigma, sigma2, zeta: whichever the curve has)."""

    reward: str
    seed: int
    out: str
    model_file: str | None = None
    reference_file: str | None = None
    c: float | None = None
    sigma: float | None = None
    sigma2: float | None = None
    zeta: float | None = None

    def constants(self):
        """psi's constants that this run has, by name: {"c": 0.42}, {"sigma2": 0.1}, or {}."""
        return {k: getattr(self, k) for k in ("c", "sigma", "sigma2", "zeta") if getattr(self, k) is not None}


def _readable(path):
    """Whether a cache file reads whole: an .npz's members, each a .npy array of numbers (no pickle) whose
    checksum holds, streamed (no array is loaded: Mario's videos are gigabytes), or a model file's init
    and weights, every member's checksum holding."""
    try:
        if path.suffix == ".npz":
            with zipfile.ZipFile(path) as archive:
                return archive.testzip() is None and all(_numeric_npy(archive, n) for n in archive.namelist())
        _check_zip(path)
        with warnings.catch_warnings():  # garbage read as a pickle makes torch warn about its protocol
            warnings.simplefilter("ignore")
            saved = common.load_torch(path)
        return isinstance(saved, dict) and {"init", "state"} <= saved.keys()
    except Exception:  # cut short, garbage, another format: torch and numpy raise many kinds
        return False


def _check_zip(path):
    """Raise ValueError unless every member of a zip archive (torch's .pt files are) reads with its checksum:
    torch.load reads a weight whose bytes changed as it is."""
    with zipfile.ZipFile(path) as archive:
        bad = archive.testzip()
    if bad is not None:
        raise ValueError(f"{Path(path).name}: {bad} fails its checksum")


def _numeric_npy(archive, name):
    """Whether a zip member is a .npy array of numbers, from its header (an object array is a pickle)."""
    npy = np.lib.format
    with archive.open(name) as fh:
        version = npy.read_magic(fh)
        header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
        return not header(fh)[2].hasobject


def cached(path, build):
    """path, once build() has made what it holds: a model file (common.model_file) for a .pt, a dict of
    arrays for an .npz. A file already there is kept (the cache: its name carries its settings' hash),
    unless it does not read: then it is made again, in a line."""
    path = Path(path)
    if path.exists() and not _readable(path):
        print(f"{path}: a damaged cache file (it does not read), made again")
        path.unlink()
    if not path.exists():
        if path.suffix == ".npz":
            common.save_npz(path, **build())
        else:
            common.save_torch(path, build())
    return path


def cpus():
    """How many CPUs this process may use: its affinity mask (a container, `taskset`, a test worker pinned
    to one core), or SLURM's --cpus-per-task where that is set. os.cpu_count() counts the machine's, and
    torch threads beyond the CPUs one really has spin against each other."""
    count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    return min(count, int(slurm)) if slurm.isdigit() and int(slurm) > 0 else count


def pick_device(name):
    """auto, cpu or cuda (Args refuses cuda where there is none)."""
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


@contextlib.contextmanager
def native_lstm(on=True):
    """With `on` (--fast), ATen's own LSTM in place of oneDNN's: faster for the one window a step of a
    reward (oneDNN reorders the weights at every call), slower for training batches; it rounds
    differently (benchmarks/README.md, "Where a run's time goes")."""
    enabled = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled and not on
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = enabled


def native_lstm_forward(model, on=True):
    """`model` with its forward run under native_lstm() when `on` (--fast): the kernel chosen once, where a
    reward's model is loaded. Returns the model."""
    if on:
        forward = model.forward

        def native_forward(*args, **kwargs):
            with native_lstm():
                return forward(*args, **kwargs)

        model.forward = native_forward
    return model


def config_hash(*parts):
    """Short stable hash of settings, used to name cache files: a changed setting retrains."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def file_hash(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


# ---------------------------------------------------------------------------
# Runs: one metrics CSV per (reward, seed) run, planned once, run in parallel processes with one progress bar
# ---------------------------------------------------------------------------
class MetricsLog:
    """One run's evaluations. Rows go to metrics.partial.csv as they come, and the wall-clock
    columns (`timing`) to timing.partial.csv, so that one seed gives a byte-identical metrics.csv;
    finish() renames both, and the run's config.partial.json, into place: until then the
    previous result of the run, if any, stays whole. Each row goes to the run's TensorBoard
    events too (TensorBoard: tensorboard.partial/, tensorboard/ once finished), at the same steps."""

    def __init__(self, run_dir, columns, timing=("sps",), resume_step=None):
        self.dir = Path(run_dir)
        self.columns = [c for c in columns if c not in timing]
        self.timing = ["step", *timing]
        self.dir.mkdir(parents=True, exist_ok=True)
        kept = []
        for name, cols in (("metrics", self.columns), ("timing", self.timing)):
            path = self.dir / f"{name}.partial.csv"
            rows = [cols]
            if resume_step is not None and path.exists():  # a resumed run keeps the rows of its checkpoint
                with open(path, newline="") as fh:
                    old = list(csv.reader(fh))
                rows += [r for r in old[1:] if old[0] == cols and _number_row(r, cols) and
                         float(r[0]) <= resume_step]
            common.atomic_write(path, lambda tmp: _write_rows(tmp, rows))
            kept += [dict(zip(cols, map(float, r))) for r in rows[1:]]
            if name == "metrics":
                self.rows = len(rows) - 1  # the rows metrics.partial.csv holds: those kept, then each logged
                self.last_step = float(rows[-1][0]) if len(rows) > 1 else 0.0
        self.folder = os.stat(self.dir).st_ino
        self.board = TensorBoard(self.dir, kept)

    def log(self, **row):
        """One evaluation's row; a column the row leaves out is NaN (a BC run has no losses)."""
        self.check()
        for name, cols in (("metrics", self.columns), ("timing", self.timing)):
            with open(self.dir / f"{name}.partial.csv", "a", newline="") as fh:
                csv.writer(fh).writerow([_fmt(row.get(c, float("nan"))) for c in cols])
        self.rows += 1
        self.last_step = float(row["step"])
        self.board.log(row)

    def check(self):
        """The run stops, in one line, when metrics.partial.csv no longer holds the rows written (removed,
        emptied, cut or edited while the run went): it does not go on to a metrics.csv without them, and no
        checkpoint records them as written."""
        self._still_there()
        header, *rows = _metrics_rows(self.dir) or [[]]
        if header != self.columns or len(rows) != self.rows or not all(_number_row(r, header) for r in rows):
            raise OSError(f"{self.dir}: its metrics.partial.csv lost rows or was changed while the run went "
                          f"({len(rows)} of {self.rows} rows are there); it stopped (the same command starts "
                          "it again)")

    def _still_there(self):
        """A run stops, in one line, when its folder or its rows were removed or replaced while it went (a
        clean-up): it does not write on into a folder made anew, to a metrics.csv without its first rows."""
        try:
            there = os.stat(self.dir).st_ino == self.folder and (self.dir / "metrics.partial.csv").exists()
        except FileNotFoundError:
            there = False
        if not there:
            raise OSError(f"{self.dir}: its folder or metrics.partial.csv was removed while the run went; it "
                          "stopped (the same command starts it again)")

    def finish(self):
        self.check()
        self.board.close()
        shutil.rmtree(self.dir / "tensorboard", ignore_errors=True)
        os.replace(self.dir / "tensorboard.partial", self.dir / "tensorboard")
        os.replace(self.dir / "timing.partial.csv", self.dir / "timing.csv")
        os.replace(self.dir / "metrics.partial.csv", self.dir / "metrics.csv")
        if (self.dir / "config.partial.json").exists():
            os.replace(self.dir / "config.partial.json", self.dir / "config.json")
        remove_checkpoint(self.dir)  # a finished run does not resume


# a metrics column's TensorBoard tag, CleanRL's names where CleanRL has the column
BOARD_TAGS = {"score": "charts/score", "train_return": "charts/episodic_return", "sps": "charts/SPS",
              "epsilon": "charts/epsilon", "reward_mean": "charts/reward_mean", "q_mean": "losses/q_values",
              "entropy": "losses/entropy"}


class TensorBoard:
    """A run's TensorBoard events (`tensorboard --logdir runs`), in <run>/tensorboard.partial/ (MetricsLog
    renames it tensorboard/ when the run has finished), written anew when the run starts: its settings
    (config.partial.json) as a text table, then the `rows` it keeps (a resumed run's, from its
    metrics.partial.csv), so that a resumed run's curves have each step once.
    A row's columns are scalars at its step: charts/score and the other evaluation columns, losses/* for
    the losses, charts/SPS; NaN (a column the row does not have) is left out."""

    def __init__(self, run_dir, rows):
        from torch.utils.tensorboard import SummaryWriter

        folder = Path(run_dir) / "tensorboard.partial"
        shutil.rmtree(folder, ignore_errors=True)
        self.writer = SummaryWriter(str(folder), flush_secs=10)
        config = json.loads(_config_text(run_dir) or "{}")
        table = "\n".join(f"|{k}|{v}|" for k, v in config.items())
        self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        for row in rows:
            self.log(row, flush=False)
        self.writer.flush()

    def log(self, row, flush=True):
        step = int(row["step"])
        for name, value in row.items():
            if name == "step" or not isinstance(value, (int, float)) or not math.isfinite(value):
                continue
            tag = BOARD_TAGS.get(name, f"losses/{name}" if "loss" in name else f"charts/{name}")
            self.writer.add_scalar(tag, value, step)
        if flush:
            self.writer.flush()

    def close(self):
        self.writer.close()


def reward_models(run, load, learnt=None):
    """(model, reference): what a run's reward wrapper reads. The model is `learnt` where the reward is
    learnt during the run (GAIfO's D), else load(file) of the run's model file; the reference is that of
    its reference file (the contrast's theta_0). None where the run has none."""
    model = learnt
    if learnt is None and run.model_file:
        model = load(run.model_file)
    reference = load(run.reference_file) if run.reference_file else None
    return model, reference


def write_reward_analysis(exp_dir, title, setting, rewards, nothing):
    """reward_analysis.md, printed too: what was played (`setting`), then the ranking table of what each
    reward pays (common.ranking_table; `nothing`: the name of the do-nothing play). Returns `rewards`."""
    text = (f"# {title}: what each internal-model reward pays\n\n{setting}\n\n"
            + common.ranking_table(rewards, nothing=nothing) + "\n")
    common.atomic_write(Path(exp_dir) / "reward_analysis.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    return rewards


def _number_row(row, columns):
    """Whether a csv row is whole: one number per column (a kill may leave a last row half written)."""
    try:
        return len(row) == len(columns) and all(isinstance(float(v), float) for v in row)
    except ValueError:
        return False


def _metrics_rows(out):
    """The header and rows of a run's metrics.partial.csv: [] where there is none."""
    try:
        with open(Path(out) / "metrics.partial.csv", newline="") as fh:
            return list(csv.reader(fh))
    except FileNotFoundError:
        return []


def log_once(out, columns, **row):
    """The metrics.csv of a run that is one row (behaviour cloning: its policy, evaluated once)."""
    log = MetricsLog(out, columns)
    log.log(**row)
    log.finish()


def _write_rows(path, rows):
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


# A run's checkpoint, written at its evaluations (DDPG and DQN: at the first episode start after one):
# networks, optimizers, RNG states and the values of its loop in checkpoint.pt (torch, no pickle of
# objects), the replay memory in replay/<slots written>.npz, each file only the slots written since
# the one before. The same command resumes from it; for DDPG and DQN the result is the same metrics.csv.
def rng_state(generator):
    """A numpy Generator's state, a dict of ints that torch.load(weights_only=True) reads back."""
    return generator.bit_generator.state


def save_checkpoint(out, step, modules, rngs, replay=None, **values):
    """Atomically: `modules` (nets and optimizers, by name), the `rngs` (numpy Generators, by name),
    torch's RNG, the new slots of `replay` (a buffer whose numpy arrays have one row per slot and
    that counts its slot writes in `writes`), and `values` (numbers, tensors, dicts of them)."""
    out = Path(out)
    state = {"config": _config_text(out), "step": step, "rows": len(_metrics_rows(out)[1:]), "values": values,
             "torch_rng": torch.get_rng_state(),
             "modules": {k: m.state_dict() for k, m in modules.items()},
             "rngs": {k: rng_state(g) for k, g in rngs.items()}}
    if replay is not None:
        saved = max([n for n in _replay_files(out) if n <= replay.writes], default=0)
        if replay.writes > saved:
            slots = _replay_slots(saved, replay.writes, replay.size)
            common.save_npz(out / "replay" / f"{replay.writes}.npz", slots=slots,
                     **{k: v[slots] for k, v in vars(replay).items() if isinstance(v, np.ndarray)})
        state["replay"] = {k: v for k, v in vars(replay).items() if not isinstance(v, np.ndarray)}
    common.save_torch(out / "checkpoint.pt", state)


def _replay_slots(saved, writes, size):
    """The slots of a replay file: those written since the checkpoint before (at `saved` writes), and the
    last one before them, which a memory may still change (flappy's FrameReplay gives a slot its action
    and reward when the next frame comes)."""
    first = max(saved - 1, 0)
    return np.arange(max(first, writes - size), writes) % size


def load_checkpoint(out, modules, rngs, replay=None, columns=None):
    """Restore in place what save_checkpoint wrote, if the run's settings are those of its checkpoint and
    its metrics.partial.csv holds the checkpoint's rows (under the header `columns`, where given); returns
    (step, values), or None (no usable checkpoint: its files are removed, the run starts anew, in a line)."""
    out = Path(out)
    try:
        _check_zip(out / "checkpoint.pt")
        state = common.load_torch(out / "checkpoint.pt")
    except FileNotFoundError:
        state = None
    except Exception as err:  # written atomically, so only a foreign or damaged file gets here
        print(f"{out}: checkpoint.pt cannot be read ({type(err).__name__}), the run starts anew")
        state = None
    if state is None or state["config"] != _config_text(out):
        remove_checkpoint(out)
        return None
    header, *rows = _metrics_rows(out) or [[]]
    rows = rows[:state.get("rows", 0)]
    if columns is not None and header != list(columns):
        print(f"{out}: its metrics.partial.csv has another header than the run writes, the run starts anew")
        remove_checkpoint(out)
        return None
    if len(rows) < state.get("rows", 0) or not all(_number_row(r, header) for r in rows):
        print(f"{out}: its metrics.partial.csv lost rows of its checkpoint or holds a damaged one, the run "
              "starts anew")
        remove_checkpoint(out)
        return None
    if replay is not None:
        writes = state["replay"]["writes"]
        for n in _replay_files(out):
            if n > writes:  # written after the checkpoint, by the run that was stopped
                (out / "replay" / f"{n}.npz").unlink()
        files = sorted(n for n in _replay_files(out) if n <= writes)
        try:  # read whole before anything is restored: a damaged file leaves the run to start anew
            saved = [_read_replay(out / "replay" / f"{n}.npz", replay) for n in files]
            chain = [_replay_slots(before, n, replay.size) for before, n in zip([0] + files, files)]
            if files[-1:] != ([writes] if writes else []) or not all(
                    np.array_equal(slots, want) for (slots, _), want in zip(saved, chain)):
                raise ValueError(f"replay/ holds {len(files)} files, not the slots of {writes} writes: "
                                 "one is missing")
        except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as err:
            print(f"{out}: its replay memory cannot be read ({type(err).__name__}: {err}), the run starts "
                  "anew")
            remove_checkpoint(out)
            return None
    for k, m in modules.items():
        m.load_state_dict(state["modules"][k])
    for k, g in rngs.items():
        g.bit_generator.state = state["rngs"][k]
    torch.set_rng_state(state["torch_rng"])
    if replay is not None:
        for slots, arrays in saved:  # oldest first: a later file overwrites the slots it reuses
            for k, v in arrays.items():
                getattr(replay, k)[slots] = v
        vars(replay).update(state["replay"])
    print(f"{out}: resumed from step {state['step']} (its checkpoint)")
    return state["step"], state["values"]


class RunLog:
    """A DDPG or DQN run's metrics.csv and its checkpoints, the one object its loop calls (run plumbing,
    none of the algorithm): step() with each step's reward and info, update() with each update's `losses`
    (named), reset(env) at an episode's end, log() at each evaluation, and save_if_due() at the end of
    every step. A row holds the evaluation's scores and what the training did since the row before: the
    return of the last finished episode, the mean training reward a step, the mean of each loss and steps
    a second. A checkpoint (save_checkpoint) is written at the first episode start after a row: the
    `named` networks, optimizers and numpy Generators, the env's action-space RNG and its RNG before that
    reset, the replay memory's new slots and these sums; the same command resumes from there, with the
    metrics.csv of a run that was never stopped (docs/engineering.md, "Resume")."""

    def __init__(self, out, columns, losses, env, replay, **named):
        self.out = out
        self.columns = columns
        self.losses = list(losses)
        self.env = env
        self.replay = replay
        self.modules = {k: v for k, v in named.items() if not isinstance(v, np.random.Generator)}
        self.rngs = {k: v for k, v in named.items() if isinstance(v, np.random.Generator)}
        self.rngs["action_space"] = env.action_space.np_random
        self.train_return = float("nan")
        self.reward_sum = 0.0
        self.updates = []
        self.start = time.time()
        self.rows = 0  # rows written so far
        self.saved_rows = 0  # the rows at the last checkpoint
        self.reset_rng = None  # the env's RNG before the reset of this step, if it had one
        self.metrics = None

    def resume(self, obs):
        """(obs, first step): the episode that started at the last checkpoint, started again, and its step,
        or (obs, 0) where there is no usable checkpoint. Opens metrics.partial.csv, keeping its rows up to
        the checkpoint's step."""
        written = [c for c in self.columns if c != "sps"]  # metrics.csv's columns (sps: in timing.csv)
        resumed = load_checkpoint(self.out, self.modules, self.rngs, self.replay, columns=written)
        self.metrics = MetricsLog(self.out, self.columns, resume_step=resumed[0] if resumed else None)
        if not resumed:
            return obs, 0
        step, values = resumed
        self.train_return = values["train_return"]
        self.reward_sum = values["reward_sum"]
        self.updates = list(values["updates"])
        self.start = time.time() - values["seconds"]  # sps counts the training before this process
        self.env.unwrapped.np_random.bit_generator.state = values["reset_rng"]
        return self.env.reset()[0], step

    def step(self, reward, info):
        self.reward_sum += reward
        if "episode" in info:  # gymnasium's RecordEpisodeStatistics, at an episode's end
            self.train_return = float(info["episode"]["r"])

    def update(self, *losses):
        self.updates.append(torch.stack(losses).detach())

    def reset(self, env):
        """env.reset(), its RNG state before it kept: a resume from this step's checkpoint does it again."""
        self.reset_rng = rng_state(env.unwrapped.np_random)
        return env.reset()

    def log(self, step, **evaluation):
        """The row of the evaluation at `step`; the next interval starts."""
        nan = [float("nan")] * len(self.losses)
        means = torch.stack(self.updates).mean(0).tolist() if self.updates else nan
        interval = step - self.metrics.last_step  # eval_every steps, or the shorter last interval
        self.metrics.log(step=step, **evaluation, train_return=self.train_return,
                         reward_mean=self.reward_sum / interval, **dict(zip(self.losses, means)),
                         sps=step / (time.time() - self.start))
        self.reward_sum = 0.0
        self.updates = []
        self.rows += 1
        report_progress(interval)

    def save_if_due(self, step):
        """A checkpoint to resume from at `step`, the next one, if this step ended an episode (reset) and a
        row was written since the last checkpoint."""
        if self.reset_rng is not None and self.rows > self.saved_rows:
            self.metrics.check()  # a checkpoint records the rows the file holds
            updates = torch.stack(self.updates) if self.updates else torch.zeros(0, len(self.losses))
            save_checkpoint(self.out, step, self.modules, self.rngs, self.replay, reset_rng=self.reset_rng,
                            train_return=self.train_return, reward_sum=self.reward_sum, updates=updates,
                            seconds=time.time() - self.start)
            self.saved_rows = self.rows
        self.reset_rng = None

    def finish(self):
        self.metrics.finish()


def _read_replay(path, replay):
    """(slots, {array name: rows}) of one replay file, checked against the memory it goes into."""
    with np.load(path, allow_pickle=False) as data:
        slots = data["slots"]
        arrays = {k: data[k] for k in data.files if k != "slots"}
    if slots.ndim != 1 or len(slots) and not 0 <= slots.min() <= slots.max() < replay.size:
        raise ValueError(f"{path.name}: slots outside the replay memory")
    for k, v in arrays.items():
        memory = getattr(replay, k, None)
        if not isinstance(memory, np.ndarray) or v.shape != (len(slots), *memory.shape[1:]):
            raise ValueError(f"{path.name}: '{k}' does not fit the replay memory")
    return slots, arrays


def remove_checkpoint(out):
    """A run's checkpoint.pt and replay/, with what a kill while they were written left (atomic_write's
    .tmp files): a folder that stays would stop the run's end, and every later --force, with an error."""
    out = Path(out)
    replay = out / "replay"
    if replay.is_dir():
        shutil.rmtree(replay)
    for path in [replay, out / "checkpoint.pt", *out.glob(".checkpoint.pt*.tmp")]:
        if path.exists():
            path.unlink()


def _replay_files(out):
    return [int(p.stem) for p in (Path(out) / "replay").glob("*.npz") if p.stem.isdigit()]


def _config_text(out):
    path = Path(out) / "config.partial.json"
    return path.read_text() if path.exists() else ""


def read_metrics(path):
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}


def settings(args):
    """The options that change what a run computes, its config.json: every Args field but the run options
    (`job`, but for the fields the script's JOB_IN_CONFIG names), the preset (a name for some of the others'
    values), the curves and seeds (a run is one of each), and those the script's NOT_IN_CONFIG names."""
    module = sys.modules[type(args).__module__]
    left_out = {"job", "preset", "rewards", "seeds", *getattr(module, "NOT_IN_CONFIG", ())}
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.name not in left_out}
    values.update({name: getattr(args.job, name) for name in getattr(module, "JOB_IN_CONFIG", ())})
    return values


_locks = {}  # run folder -> its lock (_lock), held by the process that planned it, until that ends


def plan_runs(exp_dir, args, model_for):
    """One Run per (reward, seed) in exp_dir/<reward>/seed<k>/, skipping runs that finished with the
    same settings (config.json) unless --force, and runs that another command is running now (their
    lock). model_for(reward, seed) -> what its reward reads, as Run's fields (a dict). The previous
    result of a rerun stays until the new one has finished (MetricsLog.finish); --force also drops a
    run's checkpoint."""
    runs = []
    for name in args.rewards:
        for seed in args.seeds:
            out = Path(exp_dir) / name / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            if not _lock(out):
                print(f"{name} seed {seed}: another command is running it now, skipped (give this command "
                      "again when that one has ended to plot it)")
                continue
            run = Run(name, seed, str(out), **model_for(name, seed))
            files = run.model_file if run.reference_file is None else (run.model_file, run.reference_file)
            config = dict(settings(args), reward=name, seed=seed, model=_model_id(files),
                          calibration=run.constants())
            cfg = json.dumps(config, indent=1)
            cfg_path = out / "config.json"
            finished = (out / "metrics.csv").exists() and _same_config(cfg_path, cfg)
            problem = metrics_problem(out / "metrics.csv", config) if finished else None
            if problem:
                print(f"{name} seed {seed}: its metrics.csv {problem}: run again")
                finished = False
            if finished and args.job.gif and not (out / "policy.gif").exists():
                print(f"{name} seed {seed}: finished earlier without a GIF; a finished run keeps no policy "
                      "to draw one from: --force runs it again with --gif")
            if finished and not args.job.force:
                print(f"{name} seed {seed}: finished earlier with the same settings, reused (--force reruns)")
                remove_checkpoint(out)  # what a rerun with --force, stopped, left beside it
                for leftover in ("metrics.partial.csv", "timing.partial.csv", "config.partial.json"):
                    (out / leftover).unlink(missing_ok=True)
                shutil.rmtree(out / "tensorboard.partial", ignore_errors=True)
                continue
            if args.job.force:
                remove_checkpoint(out)
            common.atomic_write(out / "config.partial.json", lambda tmp: Path(tmp).write_text(cfg))
            runs.append(run)
    return runs


def metrics_problem(path, config):
    """Why a finished run's metrics.csv cannot stand for the run (None where it can): it does not read as
    numbers under one header, has no row, or does not end at the run's last evaluation, step
    total_timesteps of its config (behaviour cloning's one row: step 0)."""
    try:
        with open(path, newline="") as fh:
            header, *rows = list(csv.reader(fh)) or [[]]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        return f"cannot be read ({type(err).__name__})"
    if header[:2] != ["step", "score"]:
        return "has no header of step and score"
    if not rows:
        return "has no row"
    if not all(_number_row(r, header) for r in rows):
        return "holds a row that is not one number a column"
    last = float(rows[-1][0])
    want = 0 if config.get("reward") == "bc" else config.get("total_timesteps")
    if want is not None and last != want:
        return f"ends at step {last:g}, not at the last evaluation ({want})"
    return None


def _same_config(path, text):
    """Whether a config.json holds these settings, in any order of its keys."""
    try:
        return json.loads(path.read_text()) == json.loads(text)
    except (OSError, ValueError):  # none, or damaged: not the same
        return False


def experiment_dir(args):
    """run_dir/exp_name, marked there (script.txt) as the folder of this script (reacher.py, ...), before
    anything is written in it. The same --exp-name given to two scripts would have rerun one's curves of
    the same name with the other's settings and overwritten its reward analysis: one line, exit 1."""
    module = sys.modules[type(args).__module__]  # the script's Args, run as __main__ or imported
    script = Path(getattr(module, "__file__", None) or module.__name__).name
    exp_dir = Path(args.job.run_dir) / args.exp_name
    owner = exp_dir / "script.txt"
    if owner.exists() and owner.read_text() != script:
        raise SystemExit(f"error: {exp_dir} holds the runs of {owner.read_text()}: give {script} another "
                         "--exp-name (or --run-dir)")
    if not owner.exists() and not args.job.plot_only:  # atomic_write makes the folder
        common.atomic_write(owner, lambda tmp: Path(tmp).write_text(script))
    return exp_dir


def _lock(out):
    """Hold the run folder's lock for the rest of this process; False if another process holds it. On Linux
    and macOS the lock is on the folder itself (flock), not a file in it that a clean-up could remove while
    it is held; on Windows, which has no flock, it is a file lock (the filelock package) on <folder>/.lock,
    which Windows does not let anyone remove while it is held open."""
    if out.resolve() in _locks:
        return True
    if fcntl is None:
        import filelock

        held = filelock.FileLock(out / ".lock")
        try:
            held.acquire(timeout=0)
        except filelock.Timeout:
            return False
        _locks[out.resolve()] = held
        return True
    folder = os.open(out, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        fcntl.flock(folder, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(folder)
        return False
    _locks[out.resolve()] = folder
    return True


def release_lock(out):
    """Let go of a run folder's lock that this process holds (a command's end does it for every lock)."""
    held = _locks.pop(Path(out).resolve())
    if isinstance(held, int):
        os.close(held)
    else:
        held.release()


def _model_id(model):
    """A run's model in its config: file names (they carry their settings' hash), not the folder, which
    may move; a tuple of files item by item."""
    if isinstance(model, (tuple, list)):
        return [_model_id(m) for m in model]
    return Path(model).name if model is not None else ""

_progress_queue = None


def init_worker(queue=None):
    """A worker process: one thread, progress to `queue`, and it dies with its parent."""
    global _progress_queue
    _progress_queue = queue
    torch.set_num_threads(1)  # one core per run: runs, not threads, use the cores
    try:  # Linux: a worker dies with its parent, even when the parent is killed hard
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    # started by a forkserver (mario.py), the parent is that server, which lives while any process holds
    # its "alive" pipe, and each child is given one: closed here, the server ends with the script that
    # started it, and this process with the server
    forkserver = getattr(getattr(mp, "forkserver", None), "_forkserver", None)
    alive = getattr(forkserver, "_forkserver_alive_fd", None)
    if alive is not None:
        os.close(alive)
        forkserver._forkserver_alive_fd = None


def interrupt(*_):
    """Ctrl-C and `kill` (SIGTERM): one KeyboardInterrupt, and the signals that come while it cleans up
    (a second Ctrl-C at once) are ignored, so that the clean-up ends and no half-written file stays."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt



def one_blas_thread_per_child():
    """numpy's BLAS threads (read when a new process imports numpy) of several workers would fight
    over the cores, busy-waiting: each child process gets one."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def report_progress(steps):
    """Called by a running run every few steps; drives the progress bar (the parent's, through the queue)."""
    if _progress_queue is not None:
        _progress_queue.put(steps)
    elif _progress_bar is not None:
        _progress_bar.update(steps)


_progress_bar = None  # run_curves' bar, for runs one after another in this process


def run_curves(exp_dir, args, run_inputs, train_curve, one_at_a_time=False):
    """Step 2 of Algorithm 1 for each (curve, seed) of args not finished yet with these settings:
    train_curve(args, run), the run reading its curve's model file(s) and constants. `run_inputs`: {curve
    or (curve, seed): Run's fields (model_file, reference_file, c, sigma, sigma2, zeta)}; a curve that reads
    no model is not in it. In parallel processes here (one_at_a_time: one after another, for runs that start
    processes of their own, Mario's A3C), or as one SLURM job array. Returns {curve: (steps, scores)} of
    the finished runs, or None when they were submitted to SLURM (--plot-only draws the figure once the
    jobs have finished). With --plot-only, only the finished runs are gathered."""
    global _progress_bar
    if not args.job.plot_only:
        def inputs_of(name, seed):
            return run_inputs.get((name, seed), run_inputs.get(name, {}))

        runs = plan_runs(exp_dir, args, inputs_of)
        script = Path(sys.modules[type(args).__module__].__file__).stem
        if args.job.launcher == "slurm":  # a job's CPUs: its run's A3C workers, or --slurm.cpus (1)
            cpus = args.job.workers if one_at_a_time else args.job.slurm.cpus or 1
            if not run_on_cluster(args, runs, script, cpus):
                return None
        elif one_at_a_time:
            _progress_bar = tqdm(total=len(runs) * args.total_timesteps, desc=f"{len(runs)} runs",
                                 unit="step", mininterval=2 if sys.stderr.isatty() else 30)
            try:
                for run in runs:
                    _progress_bar.set_postfix_str(f"{run.reward} seed {run.seed}")
                    train_curve(args, run)
            finally:
                _progress_bar.close()
                _progress_bar = None
        elif runs:
            total = args.total_timesteps * sum(run.reward != "bc" for run in runs)  # BC has no steps
            run_parallel(train_curve, args, runs, min(args.job.workers, len(runs)), total)
    finished = gather_runs(exp_dir, args.rewards, settings(args))
    if not finished:
        raise SystemExit(f"error: no finished runs under {exp_dir}")
    return finished


def run_parallel(fn, args, runs, workers, total_steps):
    """Run fn(args, run) for every Run in `workers` processes; returns the results in order.

    Ctrl-C stops every worker; finished runs keep their files, unfinished ones their checkpoint
    (load_checkpoint), from which the same command resumes them."""
    signal.signal(signal.SIGTERM, interrupt)
    one_blas_thread_per_child()
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()  # not a Manager: no server process to outlive a killed parent
    results = [None] * len(runs)
    bar = tqdm(total=total_steps, desc=f"{len(runs)} runs on {workers} workers", unit="step", smoothing=0.05,
               mininterval=0.1 if sys.stderr.isatty() else 30)  # a log file: one line per 30 s
    # the workers start with Ctrl-C ignored (a disposition that a new process keeps): the parent stops them
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_worker, initargs=(queue,))
    futures = {pool.submit(fn, args, run): i for i, run in enumerate(runs)}
    signal.signal(signal.SIGINT, handler)
    try:
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            _drain(queue, bar)
            for f in done:
                results[futures[f]] = f.result()  # re-raises a worker's error here
    except BrokenProcessPool:
        _stop(pool)
        raise SystemExit("error: a worker process died (killed, or out of memory?); finished runs are kept, "
                         "the same command resumes the others from their last checkpoint") from None
    except BaseException:
        _stop(pool)  # Ctrl-C or an error: stop the workers at once
        raise
    else:
        pool.shutdown(wait=True)
        _drain(queue, bar)
    finally:
        bar.close()
    return results


def _drain(queue, bar):
    """The steps the workers reported since the last look, onto the progress bar."""
    while True:
        try:
            bar.update(queue.get_nowait())
        except Empty:
            return


def _stop(pool):
    """Stop every worker now; the queue is not read again and nothing waits on the pool."""
    for p in list(pool._processes.values()):
        p.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


# ---------------------------------------------------------------------------
# Runs whose training is several processes (mario.py's Hogwild A3C): starting and watching them, and the
# evaluator's rows and checkpoints
# ---------------------------------------------------------------------------
def run_processes(ctx, jobs, stop, name, counter, total_steps):
    """One process of the context `ctx` for each of `jobs` ({name: (function, its arguments)}), each with
    one BLAS thread; then wait for them all (minimalRL's `for p in processes: p.join()`), the progress bar
    following `counter` (their steps, up to total_steps). An error in one of them (in_child), or a process
    that died without a word (killed), sets `stop`, stops them all (no orphans) and ends the command in one
    line; Ctrl-C too."""
    one_blas_thread_per_child()
    errors = ctx.Queue()
    procs = [ctx.Process(target=in_child, args=(job, errors, stop, *fn_args), daemon=True)
             for job, fn_args in jobs.items()]
    for p in procs:
        p.start()
    seen = 0
    try:
        while True:
            running = any(p.is_alive() for p in procs)  # then one more look at their errors and exit codes
            time.sleep(0.2)
            report_progress(min(counter.value, total_steps) - seen)
            seen = min(counter.value, total_steps)
            if not errors.empty():
                raise RuntimeError(f"{name}: {errors.get()}")
            died = [p.exitcode for p in procs if p.exitcode not in (None, 0)]  # killed: it said nothing
            if died:  # the others would wait for it for good (the evaluator, for steps that never come)
                raise SystemExit(f"error: {name}: an A3C process died (exit code {died[0]}: killed, or "
                                 "out of memory?); finished runs are kept, the same command resumes this one "
                                 "from its last checkpoint")
            if not running and errors.empty():
                break
    finally:
        stop.set()
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join()


def in_child(name, errors, stop, fn, *args):
    """fn(*args) in a child process of run_processes: Ctrl-C is the parent's, which stops the child
    through `stop`; an error goes to `errors` with its traceback, and sets `stop` for the others."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        init_worker()
        fn(*args)
    except BaseException:
        errors.put(f"{name}: {traceback.format_exc()}")
        stop.set()


def resume_shared(out, nets, counter):
    """A stopped run of shared networks resumes from the nets and Adams of its last evaluation's checkpoint
    (Evaluations): `nets` {name: (net, its Adam's shared state)} and the step counter, restored in place.
    Returns (step, values) of that checkpoint, or None."""
    resumed = load_checkpoint(out, {name: net for name, (net, _) in nets.items()}, {})
    if resumed:
        for name, (_, state) in nets.items():
            for s, saved in zip(state, resumed[1]["adam"][name]):
                for k, v in saved.items():
                    s[k].copy_(v)
        counter.value = resumed[1]["counter"]
    return resumed


class Evaluations:
    """An evaluator process's files: a row of metrics.csv per evaluation, with the interval's mean of each
    of the workers' summed `stats` (named `stat_names`, the first the steps they count) per agent step, and
    a checkpoint of each snapshot (the nets and their Adams' states) but the last. `resumed`: (step,
    values) of the checkpoint the run resumes from, or None."""

    def __init__(self, args, out, columns, counter, stats, stat_names, resumed):
        self.args = args
        self.out = out
        self.counter = counter
        self.stats = stats
        self.stat_names = stat_names
        self.first_step, saved = resumed or (-1, {"seconds": 0.0})
        self.log_file = MetricsLog(out, columns, timing=("seconds", "sps"),
                                   resume_step=self.first_step if resumed else None)
        self.start = time.time() - saved["seconds"]
        self.last_step = counter.value
        self.last_time = time.time()

    def steps(self):
        """The evaluation steps this run has not logged yet: every eval-every steps, and the last."""
        args = self.args
        every = sorted(set(range(0, args.total_timesteps, args.eval_every)) | {args.total_timesteps})
        return [step for step in every if step > self.first_step]

    def wait_for(self, step, stop):
        """Wait until the workers have passed `step`; False if they were stopped first (the rows so far stay
        in metrics.partial.csv, the last checkpoint too)."""
        while self.counter.value < step and not stop.is_set():
            time.sleep(0.05)
        return self.counter.value >= step

    def snapshot(self, local, nets):
        """local[name] <- each shared net (nets: name -> (net, its Adam's state)); the Adams' states, the
        agent steps and the interval's sums at this moment."""
        self.snapshot_step = self.counter.value
        self.now = time.time()
        self.modules = local
        self.adam = {}
        for name, (net, state) in nets.items():
            local[name].load_state_dict(net.state_dict())
            self.adam[name] = [{k: v.clone() for k, v in s.items()} for s in state]
        with self.stats.get_lock():
            sums = dict(zip(self.stat_names, self.stats[:]))
            self.stats[:] = [0.0] * len(self.stat_names)
        steps = sums.pop(self.stat_names[0]) or float("nan")
        self.means = {"reward_mean" if k == "reward" else k: v / steps for k, v in sums.items()}

    def log(self, step, **scores):
        seconds = self.now - self.start
        sps = (self.snapshot_step - self.last_step) / max(self.now - self.last_time, 1e-9)
        self.log_file.log(step=step, **scores, snapshot_step=self.snapshot_step, **self.means,
                          seconds=round(seconds, 1), sps=sps)
        if step < self.args.total_timesteps:  # Hogwild is not deterministic: resume from this snapshot
            save_checkpoint(self.out, step, self.modules, {}, adam=self.adam, counter=self.snapshot_step,
                            seconds=seconds)
        self.last_step = self.snapshot_step
        self.last_time = self.now

    def finish(self):
        self.log_file.finish()


# ---------------------------------------------------------------------------
# On a cluster: the runs of a command as one SLURM job array, through submitit (docs/engineering.md)
# ---------------------------------------------------------------------------
@dataclasses.dataclass
class Slurm:
    """--launcher slurm: each (reward, seed) run one task of a SLURM job array (submitit)."""

    partition: str | None = None
    """SLURM partition; None: the cluster's default"""
    time: int = 240
    """minutes per job; a run that needs longer is requeued at its time limit and resumes"""
    cpus: int | None = None
    """CPUs per run; None: 1 (mario.py: --workers, its A3C workers)"""
    gpus: int = 0
    """GPUs per run (with --device cuda)"""
    mem_gb: float = 8.0
    """memory per run, GB"""
    parallel: int = 256
    """array tasks running at once"""
    cluster: Literal["slurm", "local"] = "slurm"
    """local: submitit's stand-in that runs the jobs as processes here (tests, a dry run)"""
    sbatch_only: bool = False
    """print the sbatch script of the array and submit nothing"""


@dataclasses.dataclass
class RunOptions:
    """How a script's runs are run, the same in every script: where they write, how many at once, what is
    reused. None of it changes a run's result (Mario's --workers does: A3C's worker processes), so none of
    it is in a run's config.json. Each script's Args holds one as `job`; its flags have no prefix."""

    run_dir: str = "runs"
    """folder for runs, cached demos and models"""
    workers: int = dataclasses.field(default_factory=cpus)
    """processes at once: runs in parallel, one core each (mario.py: the A3C workers of each run)"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where the networks run (auto: cuda where there is one)"""
    fast: bool = False
    """faster arithmetic, with other rounding than the figures' runs (docs/engineering.md says which)"""
    plot_only: bool = False
    """only gather finished runs into figure.png and summary.md"""
    force: bool = False
    """rerun runs that already finished with the same settings"""
    launcher: Literal["local", "slurm"] = "local"
    """local: processes on this machine; slurm: one SLURM job array, via submitit (docs/engineering.md)"""
    wait: bool = False
    """with --launcher slurm: wait for the jobs, then draw the figure"""
    slurm: Slurm = dataclasses.field(default_factory=Slurm)
    gif: bool = False
    """save a GIF of each trained greedy policy next to its metrics.csv"""
    plot_reward: bool = False
    """write the reward analysis and its picture (reward_maps.png or reward_series.png), then exit: no RL"""


# the type of Args.job: its flags are --run-dir, --workers, ..., not --job.run-dir
Job = Annotated[RunOptions, tyro.conf.arg(name="")]


class ClusterRun:
    """One run as a submitit job: the train_curve of `script` in a fresh process, under the run's lock.
    Preempted or at its time limit, submitit calls checkpoint(): the job is requeued and the run resumes
    from its own checkpoint. `fields`: the script's Args as a dict (a class of __main__ is not importable
    in the job)."""

    def __init__(self, script, fields, run):
        self.script = script
        self.fields = fields
        self.run = run

    def __call__(self):
        sys.stdout.reconfigure(line_buffering=True)
        module = importlib.import_module(self.script)
        args = module.Args(**self.fields)
        if not _lock(Path(self.run.out)):
            print(f"{self.run.reward} seed {self.run.seed}: another command is running it now, skipped")
            return "skipped"
        init_worker()  # one thread, as a local run's worker (mario's A3C starts its own processes)
        module.train_curve(args, self.run)
        return "finished"

    def checkpoint(self, *args, **kwargs):
        import submitit
        return submitit.helpers.DelayedSubmission(self, *args, **kwargs)


def run_on_cluster(args, runs, script, cpus):
    """--launcher slurm: submit `runs` as one job array, each job one ClusterRun with `cpus` CPUs. Returns
    True once they have finished (--wait), False when the figure is to be drawn later (--plot-only)."""
    if not runs:
        return True
    try:
        import submitit
    except ImportError:
        raise SystemExit("error: --launcher slurm needs submitit: pip install submitit") from None
    folder = Path(args.job.run_dir).absolute() / args.exp_name / "slurm"
    # sbatch's options in submitit's names; SLURM warns a job 120 s before its time limit (USR2), and
    # submitit then requeues it
    params = {"job_name": args.exp_name, "partition": args.job.slurm.partition, "time": args.job.slurm.time,
              "cpus_per_task": cpus, "gpus_per_node": args.job.slurm.gpus or None,
              "mem": f"{args.job.slurm.mem_gb:g}GB", "array_parallelism": args.job.slurm.parallel,
              "signal_delay_s": 120, "stderr_to_stdout": True}
    if args.job.slurm.sbatch_only:
        command = f"{shlex.quote(sys.executable)} -u -m submitit.core._submit {shlex.quote(str(folder))}"
        print(submitit.slurm.slurm._make_sbatch_string(command, folder, map_count=len(runs), **params))
        return False
    if args.job.slurm.cluster == "slurm":
        executor = submitit.SlurmExecutor(folder)
        executor.update_parameters(**params)
    else:
        executor = submitit.LocalExecutor(folder)
        executor.update_parameters(timeout_min=args.job.slurm.time, stderr_to_stdout=True)
    # the jobs import the script, runner and common from this folder, wherever they start
    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(args)}
    fields["job"] = dataclasses.replace(args.job, launcher="local", wait=False)
    for out in list(_locks):  # each job takes its run's lock
        release_lock(out)
    # the jobs start with Ctrl-C ignored (the local stand-in's are processes of this terminal): a Ctrl-C of
    # --wait ends this command in its one line and leaves them running, as SLURM's jobs go on
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    with executor.batch():
        jobs = [executor.submit(ClusterRun(script, fields, run)) for run in runs]
    signal.signal(signal.SIGINT, handler)
    ids = sorted({job.job_id.split("_")[0] for job in jobs})  # an array: one id; the local stand-in: many
    print(f"submitted {len(jobs)} runs as {args.job.slurm.cluster} job{' array' if len(ids) == 1 else 's'} "
          f"{', '.join(ids)}; their logs: {folder}")
    if not args.job.wait:
        print(f"when they have finished, draw the figure: python {shlex.join(sys.argv)} --plot-only")
        return False
    for job in jobs:
        try:
            job.result()
        except Exception as err:  # submitit's FailedJobError or UncompletedJobError
            why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise SystemExit(f"error: job {job.job_id} failed ({why}); its log: {job.paths.stdout}") from None
    return True


# ---------------------------------------------------------------------------
# What a person looks at: the policy's GIF, the reward maps, the ranking table, the figure and summary
# ---------------------------------------------------------------------------
def save_gif(path, frames, fps):
    """Frames (height, width, 3) uint8 as an animated GIF playing at `fps`, written atomically."""
    from PIL import Image  # pillow comes with matplotlib

    images = [Image.fromarray(frame) for frame in frames]

    def write(tmp):
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                       loop=0)
    common.atomic_write(path, write)


def plot_reward_maps(path, maps, grid, states, xlabel, ylabel, title):
    """maps: {curve: (rewards (states, n, n) over grid x grid, the expert's actions (states, 2), the rewards
    of those (states,))}: one row a curve, one column a state (`states`: their names), the expert's action
    marked x; each panel says the fraction of the grid's actions that the expert's action earns at least
    as much as (100 %: none earns more)."""
    import matplotlib.pyplot as plt

    rows = len(maps)
    cols = len(next(iter(maps.values()))[0])
    fig, axes = plt.subplots(rows, cols, figsize=(3.1 * cols, 2.8 * rows), squeeze=False)
    for r, (label, (rewards, experts, expert_rewards)) in enumerate(maps.items()):
        for c, (reward, expert, expert_reward) in enumerate(zip(rewards, experts, expert_rewards)):
            ax = axes[r, c]
            image = ax.imshow(reward, origin="lower", extent=(grid[0], grid[-1], grid[0], grid[-1]),
                              cmap="viridis", aspect="equal")
            ax.plot(*expert, "x", color="red", markersize=9, markeredgewidth=2)
            ax.set_title(f"{states[c]}: expert >= {np.mean(reward <= expert_reward):.0%}", fontsize=8)
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
            ax.tick_params(labelsize=7)
            if c == 0:
                ax.set_ylabel(f"{label}\n{ylabel}", fontsize=8)
            if r == rows - 1:
                ax.set_xlabel(xlabel, fontsize=8)
    fig.suptitle(title + " (x: the expert's)", fontsize=10)
    fig.tight_layout()
    common.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80, format="png"))
    plt.close(fig)


_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042]

def mean_ci(values, axis=0):
    """Mean and half-width of the 95 % t-interval across seeds (0 for a single seed)."""
    values = np.asarray(values, dtype=float)
    n = values.shape[axis]
    mean = values.mean(axis=axis)
    if n < 2:
        return mean, np.zeros_like(mean)
    t = _T975[min(n - 1, len(_T975)) - 1] if n - 1 <= len(_T975) else 1.96
    return mean, t * values.std(axis=axis, ddof=1) / math.sqrt(n)


def gather_runs(exp_dir, names, wanted=None, column="score"):
    """{name: (steps, [score per seed])} for every finished run under exp_dir/<name>/seed*/; with
    `wanted` (settings()), only the runs made with those settings: the others are named and left out, as
    is a run whose config.json or metrics.csv does not read or does not reach its last evaluation."""
    out = {}
    for name in names:
        curves = []
        for path in sorted(Path(exp_dir, name).glob("seed*/metrics.csv")):
            try:
                config = json.loads(path.with_name("config.json").read_text()) if wanted is not None else {}
            except (OSError, ValueError) as err:
                print(f"{path.parent}: its config.json does not read ({type(err).__name__}), left out (the "
                      "same command without --plot-only runs it again)")
                continue
            differ = [k for k, v in (wanted or {}).items() if json.dumps(config.get(k)) != json.dumps(v)]
            problem = metrics_problem(path, config)
            if differ:
                print(f"{path.parent}: made with other settings ({', '.join(sorted(differ))}), not plotted")
            elif problem:
                print(f"{path.parent}: its metrics.csv {problem}, left out (the same command without "
                      "--plot-only runs it again)")
            else:
                curves.append(read_metrics(path))
        if curves:
            n = min(len(c["step"]) for c in curves)
            out[name] = (curves[0]["step"][:n], np.stack([c[column][:n] for c in curves]))
    return out


def state_only_table(runs, labels, reference, methods, start, lower_is_better, fraction=0.9):
    """Markdown: each state-only method's final score and the first evaluation step at which it gets
    `fraction` of the way from `start` (doing nothing's score) to the `reference` curve's final mean
    score (the hand-crafted reward's), each seed's and their mean +- 95 % CI where every seed gets there."""
    steps, scores = runs[reference]
    goal = start + fraction * (scores[:, -1].mean() - start)
    rows = [f"Goal: {goal:.4g}, {fraction * 100:.0f} % of the way from doing nothing ({start:.4g}) to the "
            f"final mean score of {labels.get(reference, reference)} ({scores[:, -1].mean():.4g}).", "",
            "| state-only method | final score (mean ± 95 % CI) | first step at the goal, per seed | "
            "mean ± 95 % CI |", "|---|---|---|---|"]
    for name in [m for m in methods if m in runs]:
        steps, scores = runs[name]
        reached = scores <= goal if lower_is_better else scores >= goal
        first = [int(steps[row.argmax()]) if row.any() else None for row in reached]
        mean, ci = mean_ci(scores[:, -1])
        final = f"{mean:.4f} ± {ci:.4f}" if len(scores) > 1 else f"{mean:.4f}"
        if None in first:
            at_goal = f"{len(first) - first.count(None)} of {len(first)} seeds get there"
        elif len(first) == 1:
            at_goal = "—"  # one seed has no interval
        else:
            step_mean, step_ci = mean_ci(first)
            at_goal = f"{step_mean:.0f} ± {step_ci:.0f}"
        per_seed = ", ".join("never" if f is None else str(f) for f in first)
        rows.append(f"| {labels.get(name, name)} | {final} | {per_seed} | {at_goal} |")
    return "\n".join(rows)


def plot_and_summarise(exp_dir, runs, labels, levels, ylabel, title, lower_is_better, note="",
                       bounds=(-np.inf, np.inf), compare=None):
    """figure.png: mean learning curve and 95 % band per reward (with fewer than 3 seeds, where a
    t-interval means nothing, each seed's curve thinly instead), dotted levels; summary.md: final
    score per curve, mean +- CI and each seed's. The bands are clipped to the score's `bounds`.
    compare: (reference curve, state-only curves, doing nothing's score) for summary.md's
    state_only_table, where the reference curve was run; the figure then has two panels, the paper's
    curves and the state-only methods beside the reference curve. The legend sits below the panels, and
    a level far outside the curves (Mario's expert) is named at the panel's edge, not drawn to scale."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp_dir = Path(exp_dir)
    palette = [f"C{k}" for k in range(10) if k != 7] + ["black"]  # C7 is gray, the levels' colour
    colors = {name: palette[k % len(palette)] for k, name in enumerate(runs)}
    panels = [(title, list(runs))]
    if compare and compare[0] in runs and any(m in runs for m in compare[1]):
        reference, methods = compare[0], [m for m in compare[1] if m in runs]
        paper = [name for name in runs if name not in methods or name.startswith("proposed")]
        peers = [reference, *[m for m in methods if m != reference]]
        peers_title = "state-only methods, " + labels.get(reference, reference)
        panels = [("the paper's curves", paper), (peers_title, peers)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.6), squeeze=False)
    rows = ["| curve | final score (mean ± 95 % CI) | seeds | per seed |", "|---|---|---|---|"]
    for name, (steps, scores) in runs.items():
        mean, ci = mean_ci(scores)
        per_seed = ", ".join(f"{s:.4g}" for s in scores[:, -1])
        interval = f"{ci[-1]:.4f}" if len(scores) > 1 else "—"  # one seed has no interval
        label = labels.get(name, name)
        rows.append(f"| {label} | {mean[-1]:.4f} ± {interval} | {scores.shape[0]} | {per_seed} |")
    handles = {}
    for ax, (panel_title, names) in zip(axes[0], panels):
        shown = []
        for name in names:
            steps, scores = runs[name]
            mean, ci = mean_ci(scores)
            color = colors[name]
            if len(steps) == 1:  # a level (no learning curve): behaviour cloning
                handles[name] = ax.axhline(mean[0], ls="--", lw=1.5, color=color)
                if ci[0] > 0:
                    ax.axhspan(mean[0] - ci[0], mean[0] + ci[0], color=color, alpha=0.08)
            else:
                (handles[name],) = ax.plot(steps, mean, lw=1.8, color=color)
                if len(scores) >= 3:
                    ax.fill_between(steps, np.maximum(mean - ci, bounds[0]), np.minimum(mean + ci, bounds[1]),
                                    color=color, alpha=0.15 if len(names) <= 4 else 0.07, lw=0)
                elif len(scores) == 2:
                    for seed_scores in scores:
                        ax.plot(steps, seed_scores, lw=0.7, alpha=0.5, color=color)
            shown += [scores.min(), scores.max()]
        low, high = min(shown), max(shown)
        span = max(high - low, 1e-9)
        for label, value in levels.items():
            if low - 0.5 * span <= value <= high + 0.5 * span:  # near the curves: drawn to scale
                ax.axhline(value, color="gray", ls=":", lw=1)
                ax.annotate(label, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8,
                            color="gray", ha="left", va="bottom")
                shown.append(value)
            else:  # far away: named at the edge it lies beyond
                above = value > high
                ax.annotate(f"{label}: {value:.4g} ({'above' if above else 'below'} this axis)",
                            (0.01, 0.98 if above else 0.02), xycoords="axes fraction", fontsize=8,
                            color="gray", ha="left", va="top" if above else "bottom")
        low, high = min(shown), max(shown)
        pad = 0.06 * max(high - low, 1e-9)
        ax.set_ylim(low - pad, high + pad)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel + (" (lower is better)" if lower_is_better else " (higher is better)"))
        ax.set_title(panel_title if len(panels) > 1 else title, fontsize=10)
        ax.grid(alpha=0.3)
    if len(panels) > 1:
        fig.suptitle(title)
    fig.legend([handles[name] for name in runs], [labels.get(name, name) for name in runs], fontsize=8,
               loc="lower center", ncol=min(len(runs), 3), frameon=False)
    fig.tight_layout(rect=(0, 0.045 * ((len(runs) + 2) // 3), 1, 1))
    common.atomic_write(exp_dir / "figure.png", lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    levels_md = "".join(f"\n- {k}: {v:.4f}" for k, v in levels.items())
    text = (
        f"# {title}\n\n{note}\n\n"
        + "\n".join(rows)
        + ("\n\nReference levels:" + levels_md if levels else "")
        + "\n"
    )
    if compare and compare[0] in runs:
        reference, methods, start = compare
        text += ("\n## The state-only methods against the hand-crafted reward\n\n"
                 + state_only_table(runs, labels, reference, methods, start, lower_is_better) + "\n")
    common.atomic_write(exp_dir / "summary.md", lambda tmp: Path(tmp).write_text(text))
    return text
