"""A small run library: what the four scripts call to run the (curve, seed) runs of a figure. None of it is
the method, and none of it calls a script: what it needs is handed to it.

In the order a script uses it: the command line (`cli`, `RunOptions`, `one_line_errors`); the cache of demos
and models (`cached`, `config_hash`); the device and the LSTM kernel; one run's folder (`plan_runs`, a lock
each, `MetricsLog`, checkpoints, `RunLog`); the launchers (`launch`: processes here, or one SLURM job array
through submitit). The figure and summary are plots.py's.
"""

import ast
import contextlib
import csv
import ctypes
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import multiprocessing as mp
import multiprocessing.spawn
import os
import pickle
import shlex
import shutil
import signal
import sys
import time
import zipfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from queue import Empty
from typing import Literal, get_args

import filelock
import numpy as np
import torch
import tyro
from tqdm import tqdm

import common
import plots


# ---------------------------------------------------------------------------
# Command line: each script's `Args` dataclass, parsed by tyro (CleanRL's convention)
# ---------------------------------------------------------------------------
Preset = Literal["smoke", "lab", "default", "paper"]
PRESET_NAMES = get_args(Preset)


def cli(cls, presets, doc, argv=None):
    """Args from a command line (sys.argv), starting from the settings of its --preset (README, "Presets"):
    any other flag overrides them, and every preset but `default` writes to <exp-name>_<preset>. tyro's own
    presets (overridable_config_cli) are a subcommand, `reacher.py smoke`: the pages and tests say
    `--preset smoke`, so the preset is read first and handed to tyro as the default."""
    argv = sys.argv[1:] if argv is None else argv
    name = "default"
    for i, word in enumerate(argv):  # the last --preset given
        if word == "--preset" and i + 1 < len(argv):
            name = argv[i + 1]
        elif word.startswith("--preset="):
            name = word.split("=", 1)[1]
    if name not in PRESET_NAMES:
        print(f"error: --preset {name}: choose one of {', '.join(PRESET_NAMES)}", file=sys.stderr)
        raise SystemExit(2)
    changes = presets[name] if name == "default" else {"exp_name": f"{cls.exp_name}_{name}", **presets[name]}
    description = (doc or "").strip().splitlines()[0]
    return tyro.cli(cls, args=argv, default=cls(preset=name, **changes), description=description)


def interrupt(*_):
    """Ctrl-C and `kill` (SIGTERM): one KeyboardInterrupt, and the signals that come while it cleans up
    (a second Ctrl-C at once) are ignored, so that the clean-up ends and no half-written file stays."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


@contextlib.contextmanager
def one_line_errors(args):
    """Around a script's main(args): a bad file, a folder that cannot be written, no memory left or Ctrl-C
    (in any phase) end the command in one line, not a traceback."""
    sys.stdout.reconfigure(line_buffering=True)  # `python script.py > log`: each status line when printed
    # a job started in the background of a shell inherits SIGINT ignored: `kill -INT` must still stop it
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    except (common.DemoError, OSError) as err:
        raise SystemExit(f"error: {err}") from None
    except MemoryError as err:
        raise SystemExit(f"error: out of memory ({err}): a smaller --buffer-size, or fewer "
                         "--workers?") from None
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


def check_ranges(args, at_least_1=(), positive=(), at_least_0=()):
    """Raise ValueError for the first named option out of its range (for Args.__post_init__)."""
    for names, ok, what in ((at_least_1, lambda v: v >= 1, "at least 1"),
                            (positive, lambda v: v > 0, "positive"),
                            (at_least_0, lambda v: v >= 0, "at least 0")):
        for name in names:
            if not ok(getattr(args, name)):
                raise ValueError(f"--{name.replace('_', '-')} must be {what}")


def check_run_options(args, curves):
    """The checks of the options every script has, for Args.__post_init__: 'all' becomes every curve,
    repeated curves and seeds count once, and bad values raise ValueError."""
    args.rewards = tuple(curves) if "all" in args.rewards else tuple(dict.fromkeys(args.rewards))
    args.seeds = tuple(dict.fromkeys(args.seeds))
    if not args.rewards or not args.seeds:
        raise ValueError("--rewards and --seeds need at least one value each")
    if not 0 <= min(args.seeds) <= max(args.seeds) < 2 ** 32:
        raise ValueError("--seeds must be integers from 0 to 2^32 - 1 (numpy's seed range)")
    if args.episode_len < 2:  # before a script's own ranges: the demonstrations are made with it too
        raise ValueError("--episode-len must be at least 2: a demonstration of one step is one transition")
    check_ranges(args, at_least_1=("total_timesteps", "eval_every"))
    if not 0 <= args.gamma < 1:
        raise ValueError("--gamma must be in [0, 1)")
    if args.job.workers < 1:
        raise ValueError("--workers must be at least 1")
    for name, value in _float_options(args):  # nan and inf pass every comparison check: refused here
        if not math.isfinite(value):
            raise ValueError(f"--{name} must be a finite number, got {value}")
    if args.eval_every > args.total_timesteps:
        raise ValueError(f"--eval-every ({args.eval_every}) must be at most --total-timesteps "
                         f"({args.total_timesteps}): a run is scored at each evaluation")
    if args.demos and not Path(args.demos).is_file():
        what = "a folder: give one file in it" if Path(args.demos).is_dir() else "no such file"
        raise ValueError(f"--demos {args.demos}: {what}")
    if args.exp_name in ("", ".", "..", "cache") or Path(args.exp_name).name != args.exp_name:
        raise ValueError(f"--exp-name {args.exp_name!r}: one folder name inside --run-dir (no '/', not "
                         "'..' or 'cache', where the demos and models are kept)")
    job = args.job
    if job.device == "cuda" and not torch.cuda.is_available() and job.launcher == "local":
        raise ValueError("--device cuda: no CUDA device is available here (use --device cpu)")
    if job.wait and job.launcher != "slurm":
        raise ValueError("--wait waits for SLURM jobs: give it with --launcher slurm")
    for name in ("time", "cpus", "parallel"):  # cpus may be None (one CPU), never 0
        if getattr(job.slurm, name) is not None and getattr(job.slurm, name) < 1:
            raise ValueError(f"--slurm.{name} must be at least 1")
    if job.slurm.gpus < 0 or job.slurm.mem_gb <= 0:
        raise ValueError("--slurm.gpus must be at least 0 and --slurm.mem-gb positive")
    run_dir = Path(job.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--run-dir {run_dir}: a file, not a folder")
    existing = next(p for p in [run_dir, *run_dir.absolute().parents] if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--run-dir {run_dir}: {existing} is not a folder that can be written to")


def cpus():
    """How many CPUs this process may use: its affinity mask (a container, `taskset`, a test worker pinned
    to one core), or SLURM's --cpus-per-task where that is set. os.cpu_count() counts the machine's, and
    torch threads beyond the CPUs one really has spin against each other."""
    count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    return min(count, int(slurm)) if slurm.isdigit() and int(slurm) > 0 else count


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
    reused. None of it changes a run's result (Mario's --workers does: its Args.job_in_config names it),
    so none of it is in a run's config.json. Args holds one as `job`; its flags have no prefix (RUN_FLAGS)."""

    run_dir: str = "runs"
    """folder for runs, cached demos and models"""
    workers: int = dataclasses.field(default_factory=cpus)
    """processes at once: runs in parallel, one core each; 1: one after another in this process (mario.py:
    the A3C workers of each run)"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where the networks run (auto: cuda where there is one)"""
    fast: bool = False
    """faster arithmetic, with other rounding than the figures' runs (benchmarks/README.md says which)"""
    plot_only: bool = False
    """only gather finished runs into figure.png and summary.md"""
    force: bool = False
    """rerun runs that already finished with the same settings"""
    launcher: Literal["local", "slurm"] = "local"
    """local: processes on this machine; slurm: one SLURM job array, via submitit (benchmarks/README.md)"""
    wait: bool = False
    """with --launcher slurm: wait for the jobs, then draw the figure"""
    slurm: Slurm = dataclasses.field(default_factory=Slurm)
    gif: bool = False
    """save a GIF of each trained greedy policy next to its metrics.csv"""
    plot_reward: bool = False
    """write the reward analysis and its picture (reward_maps.png or reward_series.png), then exit: no RL"""


# Annotated[RunOptions, RUN_FLAGS]: the flags --run-dir, --workers, not --job.run-dir
RUN_FLAGS = tyro.conf.arg(name="")


def settings(args, curve=None):
    """The options that change what a run of `curve` computes, its config.json: every Args field but the
    run options (`job`, but for the fields its Args.job_in_config names), the preset (a name for some of
    the others' values), the curves and seeds (a run is one of each), those its Args.not_in_config names,
    and those that only another curve reads (Args.curve_options: {curve: its own options}). Without a
    curve: the options of every curve's config.json."""
    own = getattr(args, "curve_options", {})
    others = [o for name, options in own.items() if name != curve for o in options]
    left_out = {"job", "preset", "rewards", "seeds", *getattr(args, "not_in_config", ()), *others}
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.name not in left_out}
    values.update({name: getattr(args.job, name) for name in getattr(args, "job_in_config", ())})
    return values


# ---------------------------------------------------------------------------
# The cache: demos and models in files named by their settings' hash
# ---------------------------------------------------------------------------
def config_hash(*parts):
    """Short stable hash of settings, used to name cache files: a changed setting retrains."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def code_id(script):
    """What identifies the code that makes a run or a cached file: a hash of the syntax trees (comments and
    layout left out) of its script (a path) and of the shared modules a run goes through."""
    files = [Path(script).resolve(), Path(common.__file__).resolve(), Path(__file__).resolve()]
    return config_hash(*[_syntax_hash(str(f), os.stat(f).st_mtime_ns) for f in files])


@functools.lru_cache(maxsize=16)
def _syntax_hash(path, mtime_ns):
    return config_hash(ast.dump(ast.parse(Path(path).read_text())))


def file_hash(path):
    """A file's content hash, read once while the file stays as it is (plan_runs asks it for each run that
    reads the demos, and the demos were hashed before)."""
    stat = os.stat(path)
    return _content_hash(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=32)
def _content_hash(path, size, mtime_ns):
    with open(path, "rb") as fh:  # streamed: Mario's videos are gigabytes
        return hashlib.file_digest(fh, "sha256").hexdigest()[:12]


def _numeric_npy(archive, name):
    """Whether a zip member is a .npy array of numbers, from its header (an object array is a pickle)."""
    npy = np.lib.format
    with archive.open(name) as fh:
        version = npy.read_magic(fh)
        header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
        return not header(fh)[2].hasobject


def _readable(path):
    """Whether a cache file reads whole: an .npz's members, each a .npy array of numbers (no pickle) whose
    checksum holds, streamed (no array is loaded: Mario's videos are gigabytes), or a model file's init
    and weights, every member's checksum holding."""
    try:
        if path.suffix == ".npz":
            with zipfile.ZipFile(path) as archive:
                return archive.testzip() is None and all(_numeric_npy(archive, n) for n in archive.namelist())
        saved = common.read_pt(path)
        return isinstance(saved, dict) and {"init", "state"} <= saved.keys()
    except Exception:  # cut short, garbage, another format: torch and numpy raise many kinds
        return False


def cached(path, build):
    """path, once build() has made what it holds: a model file (common.model_file) for a .pt, a dict of
    arrays for an .npz. A file already there is kept (its name carries its settings' hash), unless it does
    not read: then it is made again, in a line."""
    path = Path(path)
    make_folders(path.parent.parent.parent, path.parent)  # <run-dir>/cache/<script>/
    common.remove_stale_temporaries(path.parent)  # the cache's other files' too
    # one command builds it at a time (another waits, then reads it); what a kill left half written goes
    with filelock.FileLock(path.parent / f".{path.name}.lock"):
        if path.exists() and not _readable(path):  # a folder in its place too
            print(f"{path}: a damaged cache file (it does not read), made again")
            remove_path(path)
        # the code that builds it (the script that `build` is written in) is recorded beside it; an entry
        # made by other code is reused, its settings being the same, with a word (Mario's theta' takes 40 min)
        code = path.with_name(path.name + ".code")
        made_by = code_id(inspect.getfile(build))
        if not path.exists():
            if path.suffix == ".npz":
                common.save_npz(path, **build())
            else:
                common.save_torch(path, build())
            common.atomic_write(code, lambda tmp: Path(tmp).write_text(made_by))
        elif common.read_if_whole(common.read_text, code, "") != made_by:
            print(f"{path}: made by other code than this {Path(inspect.getfile(build)).name} and the run "
                  "library's, reused: its settings are the same (remove it to make it again)")
    return path


# ---------------------------------------------------------------------------
# The device and the LSTM kernel
# ---------------------------------------------------------------------------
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
    """`model` with its forward run under native_lstm() when `on` (--fast). Returns the model."""
    if on:
        forward = model.forward

        def native_forward(*args, **kwargs):
            with native_lstm():
                return forward(*args, **kwargs)

        model.forward = native_forward
    return model


# ---------------------------------------------------------------------------
# One run: its folder, lock, metrics.csv and TensorBoard events
# ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Run:
    """One (reward, seed) training run: where it writes, and what its reward reads, fixed before RL: the
    model's file (theta's, or behaviour cloning's policy), the contrast curve's theta_0 file
    (reference_file), the demonstrations that GAIfO and BCO learn from during the run (demo_file), and the
    constants of psi measured from data (c, sigma, sigma2, zeta: whichever the curve has)."""

    reward: str
    seed: int
    out: str
    model_file: str | None = None
    reference_file: str | None = None
    demo_file: str | None = None
    c: float | None = None
    sigma: float | None = None
    sigma2: float | None = None
    zeta: float | None = None

    def constants(self):
        """psi's constants that this run has, by name: {"c": 0.42}, {"sigma2": 0.1}, or {}."""
        return {k: getattr(self, k) for k in ("c", "sigma", "sigma2", "zeta") if getattr(self, k) is not None}

    def inputs(self):
        """The files this run reads, as its config.json names them: the name of a cached file (it carries its
        settings' hash), and the content hash of the demonstrations read during the run (a --demos file may
        be rewritten at the same path)."""
        demos = f"{Path(self.demo_file).name} {file_hash(self.demo_file)}" if self.demo_file else None
        files = [Path(f).name for f in (self.model_file, self.reference_file) if f] + [demos] * bool(demos)
        return files[0] if len(files) == 1 else files or ""


def clear_wrong_kinds(folder, files=(), folders=()):
    """Remove, in a line each, what stands in a folder where one of its `files` belongs but is a folder, or
    where one of its `folders` belongs but is not one: a path of the wrong kind is damage."""
    for name, folder_wanted in [*((f, False) for f in files), *((f, True) for f in folders)]:
        path = Path(folder) / name
        if (path.is_dir() and not path.is_symlink()) != folder_wanted and os.path.lexists(path):
            print(f"{path}: a {'file' if folder_wanted else 'folder'} where a "
                  f"{'folder' if folder_wanted else 'file'} belongs, removed")
            remove_path(path)


def make_folders(top, folder):
    """mkdir -p of `folder`, a folder below `top`; a file in the place of one of the folders below `top`
    (clear_wrong_kinds) is removed in a line, never one at `top` or above it (the user's)."""
    top = Path(top)
    below = [f for f in reversed(Path(folder).relative_to(top).parents) if f != Path(".")]
    for part in [*below, Path(folder).relative_to(top)]:
        clear_wrong_kinds((top / part).parent, folders=[part.name])
    Path(folder).mkdir(parents=True, exist_ok=True)


def remove_path(path):
    """A file, a link or a folder with all in it; nothing where there is none."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def experiment_dir(args, script):
    """run_dir/exp_name, marked there (script.txt) as the folder of `script` (reacher.py, ...), before
    anything is written in it. The same --exp-name given to two scripts would have rerun one's curves of
    the same name with the other's settings and overwritten its reward analysis: one line, exit 1."""
    exp_dir = Path(args.job.run_dir) / args.exp_name
    if not args.job.plot_only:
        make_folders(args.job.run_dir, exp_dir)
    common.remove_stale_temporaries(exp_dir)  # what a kill left half written (its figure, summary, ...)
    owner = exp_dir / "script.txt"
    there = common.read_if_whole(common.read_text, owner, "").strip() if owner.is_file() else None
    if there is not None and there not in [p.name for p in Path(__file__).parent.glob("*.py")]:
        # edited or damaged: the runs' config.json say whose the folder is
        there = None if _only_runs_of(args, exp_dir) else "another script (its script.txt names none)"
        if there is None:
            print(f"{owner}: damaged (it names no script of this folder), written anew for {script}")
    if there is not None and there != script:
        raise SystemExit(f"error: {exp_dir} holds the runs of {there}: give {script} another "
                         "--exp-name (or --run-dir)")
    if there is None and not args.job.plot_only:  # atomic_write makes the folder
        common.atomic_write(owner, lambda tmp: Path(tmp).write_text(script))
    return exp_dir


def _only_runs_of(args, exp_dir):
    """Whether every run of an experiment's folder whose config.json reads can be this script's: none holds
    a setting that this script has not (one of an older version of it may lack some)."""
    for path in Path(exp_dir).glob("*/seed*/config.json"):
        try:
            config = common.read_json(path)
        except (OSError, common.DamagedFile):  # a damaged one is its run's to redo
            continue
        made = {"reward", "seed", "model", "calibration", "code"}
        if isinstance(config, dict) and not set(config) <= {*settings(args, config.get("reward")), *made}:
            return False
    return True


# run folder -> its lock, held by the process that planned it until that ends (or lets go): a FileLock
# object that nothing refers to lets go of its lock
_locks = {}


def lock(out):
    """Hold the run folder's lock (filelock, on <folder>/../.<folder>.lock beside it: a clean-up of the
    folder leaves it) for the rest of this process; False if another process holds it."""
    out = Path(out).resolve()
    if out not in _locks:
        held = filelock.FileLock(out.parent / f".{out.name}.lock")
        try:
            held.acquire(timeout=0)
        except filelock.Timeout:
            return False
        _locks[out] = held
    return True


def release_lock(out):
    """Let go of a run folder's lock that this process holds (a command's end does it for every lock)."""
    _locks.pop(Path(out).resolve()).release()


RUN_FILES = ("config.json", "config.partial.json", "metrics.csv", "metrics.partial.csv", "timing.csv",
             "timing.partial.csv", "checkpoint.pt", "policy.gif")  # and its folders replay/, tensorboard/


def plan_runs(exp_dir, args, run_inputs):
    """One Run per (reward, seed) in exp_dir/<reward>/seed<k>/, skipping runs that finished with the same
    settings (config.json) unless --force, and runs that another command is running now (their lock).
    run_inputs: {curve, or (curve, seed): what its reward reads, as Run's fields}; a curve that reads
    nothing is not in it. The previous result of a rerun stays until the new one has finished
    (MetricsLog.finish); --force also drops a run's checkpoint."""
    runs = []
    code = code_id(inspect.getfile(type(args)))  # the script whose Args these are, and the run library
    for name in args.rewards:
        for seed in args.seeds:
            out = Path(exp_dir) / name / f"seed{seed}"
            make_folders(exp_dir, out)
            if not lock(out):
                print(f"{name} seed {seed}: another command is running it now, skipped (give this command "
                      "again when that one has ended to plot it)")
                continue
            for folder in (out, out / "replay"):  # what a kill left half written
                common.remove_stale_temporaries(folder)
            clear_wrong_kinds(out, RUN_FILES, ("replay", "tensorboard", "tensorboard.partial"))
            clear_wrong_kinds(out / "replay", [p.name for p in out.glob("replay/*.npz")])
            run = Run(name, seed, str(out), **run_inputs.get((name, seed), run_inputs.get(name, {})))
            config = dict(settings(args, name), reward=name, seed=seed, model=run.inputs(),
                          calibration=run.constants(), code=code)
            cfg = json.dumps(config, indent=1)
            done = common.read_if_whole(common.read_json, out / "config.json")
            finished = (out / "metrics.csv").exists() and done == json.loads(cfg)
            if not finished and isinstance(done, dict) and {**done, "code": code} == json.loads(cfg):
                print(f"{name} seed {seed}: finished earlier with the same settings by other code (its "
                      "script or the run library changed since): run again")
            problem = plots.metrics_problem(out / "metrics.csv", config) if finished else None
            if problem:
                print(f"{name} seed {seed}: its metrics.csv {problem}: run again")
                finished = False
            if finished and args.job.gif and not (out / "policy.gif").exists():
                print(f"{name} seed {seed}: finished earlier without a GIF; a finished run keeps no policy "
                      "to draw one from: --force runs it again with --gif")
            if finished and not args.job.force:
                print(f"{name} seed {seed}: finished earlier with the same settings, reused (--force reruns)")
                remove_checkpoint(out)  # what a rerun with --force, stopped, left beside it
                for leftover in ("metrics.partial.csv", "timing.partial.csv", "config.partial.json",
                                 "tensorboard.partial"):
                    remove_path(out / leftover)
                continue
            if args.job.force:
                remove_checkpoint(out)
            common.atomic_write(out / "config.partial.json", lambda tmp: Path(tmp).write_text(cfg))
            runs.append(run)
    return runs


def _write_rows(path, rows):
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def _config_text(out):
    """The run's config.partial.json, as plan_runs wrote it ("" where it is missing or damaged)."""
    return common.read_if_whole(common.read_text, Path(out) / "config.partial.json", "")


def _csv_rows(path):
    """The rows of a csv file: [] where there is none, [["damaged"]] where it does not read."""
    return common.read_if_whole(common.read_csv, path, [["damaged"]]) if Path(path).exists() else []


# a metrics column's TensorBoard tag, CleanRL's names where CleanRL has the column
BOARD_TAGS = {"score": "charts/score", "train_return": "charts/episodic_return", "sps": "charts/SPS",
              "epsilon": "charts/epsilon", "reward_mean": "charts/reward_mean", "q_mean": "losses/q_values",
              "entropy": "losses/entropy", "d_expert_acc": "gaifo/d_expert_accuracy",
              "d_agent_acc": "gaifo/d_agent_accuracy"}


class MetricsLog:
    """One run's evaluations. Rows go to metrics.partial.csv as they come, and the wall-clock columns
    (`timing`) to timing.partial.csv, so that one seed gives a byte-identical metrics.csv; finish() renames
    both, and the run's config.partial.json, into place: until then the previous result of the run, if
    any, stays whole. Each row goes to the run's TensorBoard events too (tensorboard.partial/, tensorboard/
    once finished: charts/score, losses/*, charts/SPS, ...); a resumed run's writer purges the events after
    its checkpoint's step (SummaryWriter's purge_step), so that each step is there once."""

    def __init__(self, run_dir, columns, timing=("sps",), resume_step=None):
        from torch.utils.tensorboard import SummaryWriter

        self.dir = Path(run_dir)
        self.columns = [c for c in columns if c not in timing]
        self.timing = ["step", *timing]
        self.dir.mkdir(parents=True, exist_ok=True)
        for name, cols in (("metrics", self.columns), ("timing", self.timing)):
            path = self.dir / f"{name}.partial.csv"
            rows = [cols]
            if resume_step is not None and path.exists():  # a resumed run keeps the rows of its checkpoint
                old = _csv_rows(path) or [[]]
                rows += [r for r in old[1:] if old[0] == cols and plots.whole_row(r, cols) and
                         float(r[0]) <= resume_step]
            common.atomic_write(path, lambda tmp: _write_rows(tmp, rows))
            if name == "metrics":
                self.rows = len(rows) - 1  # the rows metrics.partial.csv holds: those kept, then each logged
                self.last_step = float(rows[-1][0]) if len(rows) > 1 else 0.0
        self.folder = os.stat(self.dir).st_ino
        events = self.dir / "tensorboard.partial"
        if resume_step is None:
            shutil.rmtree(events, ignore_errors=True)
        purge = None if resume_step is None else int(resume_step) + 1
        self.board = SummaryWriter(str(events), flush_secs=10, purge_step=purge)
        if resume_step is None:
            config = common.read_if_whole(common.read_json, self.dir / "config.partial.json", {})
            table = "\n".join(f"|{k}|{v}|" for k, v in config.items())
            self.board.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)

    def log(self, **row):
        """One evaluation's row; a column the row leaves out is NaN (a BC run has no losses)."""
        self.check()
        for name, cols in (("metrics", self.columns), ("timing", self.timing)):
            with open(self.dir / f"{name}.partial.csv", "a", newline="") as fh:
                values = [row.get(c, float("nan")) for c in cols]
                csv.writer(fh).writerow([f"{v:.6g}" if isinstance(v, float) else v for v in values])
        self.rows += 1
        self.last_step = float(row["step"])
        for name, value in row.items():  # NaN (a column the row does not have) is left out
            if name != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                tag = BOARD_TAGS.get(name, f"losses/{name}" if "loss" in name else f"charts/{name}")
                self.board.add_scalar(tag, value, int(row["step"]))
        self.board.flush()

    def check(self):
        """The run stops, in one line, when its folder was removed or replaced, or its metrics.partial.csv no
        longer holds the rows written (removed, emptied, cut or edited while the run went): it does not go on
        to a metrics.csv without them, and no checkpoint records them as written."""
        try:
            there = os.stat(self.dir).st_ino == self.folder and (self.dir / "metrics.partial.csv").exists()
        except FileNotFoundError:
            there = False
        if not there:
            raise OSError(f"{self.dir}: its folder or metrics.partial.csv was removed while the run went; it "
                          "stopped (the same command starts it again)")
        header, *rows = _csv_rows(self.dir / "metrics.partial.csv") or [[]]
        if (header != self.columns or len(rows) != self.rows
                or not all(plots.whole_row(r, header) for r in rows)):
            raise OSError(f"{self.dir}: its metrics.partial.csv lost rows or was changed while the run went "
                          f"({len(rows)} of {self.rows} rows are there); it stopped (the same command starts "
                          "it again)")

    def finish(self):
        self.check()
        self.board.close()
        remove_path(self.dir / "tensorboard")
        os.replace(self.dir / "tensorboard.partial", self.dir / "tensorboard")
        os.replace(self.dir / "timing.partial.csv", self.dir / "timing.csv")
        os.replace(self.dir / "metrics.partial.csv", self.dir / "metrics.csv")
        if (self.dir / "config.partial.json").exists():
            os.replace(self.dir / "config.partial.json", self.dir / "config.json")
        remove_checkpoint(self.dir)  # a finished run does not resume


def log_once(out, columns, **row):
    """The metrics.csv of a run that is one row (behaviour cloning: its policy, evaluated once)."""
    log = MetricsLog(out, columns)
    log.log(**row)
    log.finish()


# ---------------------------------------------------------------------------
# Checkpoints, written at a run's evaluations (DDPG and DQN: at the first episode start after one): networks,
# optimizers, RNG states and the values of its loop in checkpoint.pt (torch, no pickle of objects), the
# replay memory in replay/<slots written>.npz, each file only the slots written since the one before. The
# same command resumes from it; for DDPG and DQN the result is the same metrics.csv.
# ---------------------------------------------------------------------------
def save_checkpoint(out, step, modules, rngs, replay=None, **values):
    """Atomically: `modules` (nets and optimizers, by name), the `rngs` (numpy Generators, by name),
    torch's RNG, the new slots of `replay` (a buffer whose numpy arrays have one row per slot and
    that counts its slot writes in `writes`), and `values` (numbers, tensors, dicts of them)."""
    out = Path(out)
    rows = _csv_rows(out / "metrics.partial.csv")
    state = {"config": _config_text(out), "step": step, "rows": len(rows[1:]), "rows_hash": config_hash(rows),
             "values": values, "torch_rng": torch.get_rng_state(),
             "modules": {k: m.state_dict() for k, m in modules.items()},
             "rngs": {k: g.bit_generator.state for k, g in rngs.items()}}  # dicts of ints: weights_only
    if replay is not None:
        saved = max([n for n in _replay_files(out) if n <= replay.writes], default=0)
        if replay.writes > saved:
            slots = _replay_slots(saved, replay.writes, replay.size)
            common.save_npz(out / "replay" / f"{replay.writes}.npz", slots=slots, run_id=_run_id(out),
                            **{k: v[slots] for k, v in vars(replay).items() if isinstance(v, np.ndarray)})
        state["replay"] = {k: v for k, v in vars(replay).items() if not isinstance(v, np.ndarray)}
    common.save_torch(out / "checkpoint.pt", state)


def _replay_slots(saved, writes, size):
    """The slots of a replay file: those written since the checkpoint before (at `saved` writes), and the
    last one before them, which a memory may still change (flappy's FrameReplay gives a slot its action
    and reward when the next frame comes)."""
    first = max(saved - 1, 0)
    return np.arange(max(first, writes - size), writes) % size


def _replay_files(out):
    return [int(p.stem) for p in (Path(out) / "replay").glob("*.npz") if p.stem.isdigit()]


def _run_id(out):
    """The identity of the run in `out`: its settings' hash (config.partial.json, seed and inputs in it)."""
    return np.frombuffer(hashlib.sha256(_config_text(out).encode()).digest(), np.uint8)


def _read_replay(path, replay):
    """(slots, {array name: rows}) of one replay file, checked against the run and the memory it goes into."""
    arrays = common.read_npz(path)
    slots, run_id = arrays.pop("slots"), arrays.pop("run_id", None)
    if run_id is None or not np.array_equal(run_id, _run_id(path.parent.parent)):
        raise ValueError(f"{path.name}: written by another run (other settings, seed or inputs)")
    if slots.ndim != 1 or len(slots) and not 0 <= slots.min() <= slots.max() < replay.size:
        raise ValueError(f"{path.name}: slots outside the replay memory")
    for k, v in arrays.items():
        memory = getattr(replay, k, None)
        if not isinstance(memory, np.ndarray) or v.shape != (len(slots), *memory.shape[1:]):
            raise ValueError(f"{path.name}: '{k}' does not fit the replay memory")
    return slots, arrays


def _starts_anew(out, why):
    print(f"{out}: {why}, the run starts anew")
    remove_checkpoint(out)


def load_checkpoint(out, modules, rngs, replay=None, columns=None):
    """Restore in place what save_checkpoint wrote, if the run's settings are those of its checkpoint and
    its metrics.partial.csv holds the checkpoint's rows (under the header `columns`, where given); returns
    (step, values), or None (no usable checkpoint: its files are removed, the run starts anew, in a line)."""
    out = Path(out)
    try:
        state = common.read_pt(out / "checkpoint.pt")
    except FileNotFoundError:
        state = None
    except common.DamagedFile as err:  # written atomically, so only a foreign or damaged file gets here
        print(f"{err}: the run starts anew")
        state = None
    if state is None:
        return remove_checkpoint(out)
    if not isinstance(state, dict) or state.get("config") != _config_text(out):
        return _starts_anew(out, "its checkpoint.pt is of other settings (or of another run)")
    header, *rows = _csv_rows(out / "metrics.partial.csv") or [[]]
    rows = rows[:state.get("rows", 0)]
    if columns is not None and header != list(columns):
        return _starts_anew(out, "its metrics.partial.csv has another header than the run writes")
    if config_hash([header, *rows]) != state.get("rows_hash"):  # a row lost, cut or changed since
        return _starts_anew(out, "its metrics.partial.csv lost rows of its checkpoint or holds a damaged one")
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
        except (ValueError, KeyError) as err:  # common.DamagedFile, or a file that does not fit the run
            return _starts_anew(out, f"its replay memory cannot be read ({err})")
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


def remove_checkpoint(out):
    """A run's checkpoint.pt and replay/, with what a kill while they were written left (atomic_write's
    .tmp files): a folder that stays would stop the run's end, and every later --force, with an error."""
    out = Path(out)
    for path in [out / "replay", out / "checkpoint.pt", *out.glob(".checkpoint.pt*.tmp")]:
        remove_path(path)


class RunLog:
    """A DDPG or DQN run's metrics.csv and its checkpoints, the one object its loop calls (run plumbing,
    none of the algorithm): step() with each step's reward and info, update() with each update's `losses`
    (named), env_reset(env) at an episode's end, log() at each evaluation, and save_if_due() at the end of
    every step. A row holds the evaluation's scores and what the training did since the row before: the
    return of the last finished episode, the mean training reward a step, the mean of each loss and steps
    a second. A checkpoint (save_checkpoint) is written at the first episode start after a row: the
    `named` networks, optimizers and numpy Generators, the env's action-space RNG and its RNG before that
    reset, the replay memory's new slots and these sums; the same command resumes from there, with the
    metrics.csv of a run that was never stopped (benchmarks/README.md, "Resume"). `learnt`: a reward learnt
    during the run (common.GAIfO): its modules are saved too, and its measures of each update (`accuracy`)
    are columns of their own (`columns`), averaged as the losses are."""

    def __init__(self, out, columns, losses, env, replay, learnt=None, **named):
        self.out = out
        extra = list(learnt.columns) if learnt else []
        self.columns = [c for c in columns if c != "sps"] + extra + ["sps"] * ("sps" in columns)
        self.losses = list(losses) + extra
        self.learnt = learnt
        named.update(learnt.modules() if learnt else {})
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
        values = torch.stack(losses).detach()
        if self.learnt:  # its measures of the update: GAIfO's D accuracy
            values = torch.cat([values, self.learnt.accuracy.to(values.device)])
        self.updates.append(values)

    def env_reset(self, env):
        """env.reset(), its RNG state before it kept: a resume from this step's checkpoint does it again."""
        self.reset_rng = env.unwrapped.np_random.bit_generator.state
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
        """A checkpoint to resume from at `step`, the next one, if this step ended an episode (env_reset) and
        a row was written since the last checkpoint."""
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


# ---------------------------------------------------------------------------
# Launchers: the planned runs in processes here, one core each, or as one SLURM job array
# ---------------------------------------------------------------------------
# where report_progress counts: the progress bar, or in a worker process the queue to the parent's (set
# once per process, so that a script's loop calls report_progress(steps) without a bar handed down to it)
_progress = None


def report_progress(steps):
    """Called by a running run every few steps; drives the progress bar (the parent's, through the queue)."""
    if isinstance(_progress, tqdm):
        _progress.update(steps)
    elif _progress is not None:
        _progress.put(steps)


def worker_context(preload=()):
    """Where worker processes start: forked from one server process that imported torch (and `preload`)
    once, not from this process, whose threads a fork would copy in a bad state. One starts in a fraction
    of a second, not the 4-5 s of importing torch again, and torch._dynamo, which a process's first
    optimizer step imports. Windows has no fork server: there each process starts anew (spawn)."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["torch", "torch._dynamo", "gymnasium", "tyro", "tqdm", *preload])
    return ctx


def init_worker(queue=None):
    """A worker process: one thread, progress to `queue`, and it dies with its parent."""
    global _progress
    _progress = queue
    torch.set_num_threads(1)  # one core per run: runs, not threads, use the cores
    try:  # Linux: a worker dies with its parent, even when the parent is killed hard
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    # a fork server lives while any process holds its "alive" pipe, and each child gets one: closed, the
    # server ends with the script, and this process with the server (multiprocessing has no public call)
    server = getattr(getattr(mp, "forkserver", None), "_forkserver", None)
    if getattr(server, "_forkserver_alive_fd", None) is not None:
        os.close(server._forkserver_alive_fd)
        server._forkserver_alive_fd = None


def init_child(queue=None):
    """A process that a script started (run_parallel's workers, Mario's A3C processes): Ctrl-C is the
    parent's, which stops it; then as every worker (init_worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    init_worker(queue)


def one_blas_thread_per_child():
    """numpy's BLAS threads (read when a new process imports numpy) of several workers would fight
    over the cores, busy-waiting: each child process gets one."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def launch(args, runs, train_curve, exp_name, one_at_a_time=False):
    """Step 2 of Algorithm 1 for each planned Run: train_curve(args, run), in parallel processes here, or
    one after another in this process (one_at_a_time, for runs that start processes of their own, Mario's
    A3C; or --workers 1), or as one SLURM job array. Returns False when they were submitted to SLURM and not
    waited for (--plot-only draws the figure once the jobs have finished), else True."""
    global _progress
    if args.job.launcher == "slurm":  # a job's CPUs: its run's A3C workers, or --slurm.cpus (1)
        return run_on_cluster(args, runs, train_curve, exp_name,
                              args.job.workers if one_at_a_time else args.job.slurm.cpus or 1)
    if one_at_a_time or args.job.workers == 1:
        threads = torch.get_num_threads()
        if not one_at_a_time:
            torch.set_num_threads(1)  # as a worker process has: the same bytes as with --workers 2
        _progress = tqdm(total=len(runs) * args.total_timesteps, desc=f"{len(runs)} runs", unit="step",
                         mininterval=2 if sys.stderr.isatty() else 30)
        try:
            for run in runs:
                _progress.set_postfix_str(f"{run.reward} seed {run.seed}")
                train_curve(args, run)
        finally:
            _progress.close()
            _progress = None
            torch.set_num_threads(threads)
    elif runs:
        total = args.total_timesteps * sum(run.reward != "bc" for run in runs)  # BC has no steps
        run_parallel(train_curve, args, runs, min(args.job.workers, len(runs)), total)
    return True


def run_parallel(fn, args, runs, workers, total_steps):
    """Run fn(args, run) for every Run in `workers` processes; returns the results in order.

    Ctrl-C stops every worker; finished runs keep their files, unfinished ones their checkpoint
    (load_checkpoint), from which the same command resumes them."""
    signal.signal(signal.SIGTERM, interrupt)
    one_blas_thread_per_child()
    ctx = worker_context()
    queue = ctx.Queue()  # not a Manager: no server process to outlive a killed parent
    results = [None] * len(runs)
    bar = tqdm(total=total_steps, desc=f"{len(runs)} runs on {workers} workers", unit="step", smoothing=0.05,
               mininterval=0.1 if sys.stderr.isatty() else 30)  # a log file: one line per 30 s
    # the workers start with Ctrl-C ignored (a disposition that a new process keeps, before init_child sets
    # it again): the parent stops them
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_child, initargs=(queue,))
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
    """Stop every worker now (this process's children: the pool's); nothing waits on the pool."""
    for p in mp.active_children():
        p.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


class ClusterRun:
    """One run as a submitit job: fn(args, run) in a fresh process, under the run's lock. fn and args are
    pickled by reference, as multiprocessing's spawn does: a script run as __main__ is imported again from
    its file (main_path) as the job's __main__, so that its worker processes find its functions too.
    Preempted or at its time limit, submitit calls checkpoint(): the job is requeued and the run resumes
    from its own checkpoint."""

    def __init__(self, fn, args, run):
        self.main_path = str(Path(fn.__code__.co_filename).resolve()) if fn.__module__ == "__main__" else None
        self.call = pickle.dumps((fn, args))
        self.run = run

    def __call__(self):
        sys.stdout.reconfigure(line_buffering=True)
        if self.main_path:
            multiprocessing.spawn.import_main_path(self.main_path)
        fn, args = pickle.loads(self.call)
        if not lock(Path(self.run.out)):
            print(f"{self.run.reward} seed {self.run.seed}: another command is running it now, skipped")
            return "skipped"
        init_worker()  # one thread, as a local run's worker (mario's A3C starts its own processes)
        fn(args, self.run)
        return "finished"

    def checkpoint(self, *args, **kwargs):
        import submitit
        return submitit.helpers.DelayedSubmission(self, *args, **kwargs)


def sbatch_script(folder, count, params):
    """The sbatch script of a job array of `count` tasks, as submitit's SlurmExecutor writes it (submitit
    has no public call for the text alone; this is what --slurm.sbatch-only prints)."""
    lines = ["#!/bin/bash", f"#SBATCH --job-name={params['job_name']}",
             f"#SBATCH --array=0-{count - 1}%{min(count, params['array_parallelism'])}",
             f"#SBATCH --cpus-per-task={params['cpus_per_task']}", f"#SBATCH --mem={params['mem']}",
             f"#SBATCH --time={params['time']}", f"#SBATCH --signal=USR2@{params['signal_delay_s']}",
             f"#SBATCH --output={folder}/%A_%a_0_log.out", "#SBATCH --open-mode=append"]
    if params["partition"]:
        lines.append(f"#SBATCH --partition={params['partition']}")
    if params["gpus_per_node"]:
        lines.append(f"#SBATCH --gpus-per-node={params['gpus_per_node']}")
    command = f"{shlex.quote(sys.executable)} -u -m submitit.core._submit {shlex.quote(str(folder))}"
    srun = f"srun --unbuffered --output {folder}/%j_%t_log.out {command}"
    return "\n".join(lines + ["", "# command", srun])


def run_on_cluster(args, runs, fn, exp_name, cpus):
    """--launcher slurm: submit `runs` as one job array, each job one ClusterRun with `cpus` CPUs. Returns
    True once they have finished (--wait), False when the figure is to be drawn later (--plot-only)."""
    if not runs:
        return True
    try:
        import submitit
    except ImportError:
        raise SystemExit("error: --launcher slurm needs submitit: pip install submitit") from None
    folder = Path(args.job.run_dir).absolute() / exp_name / "slurm"
    slurm = args.job.slurm
    # sbatch's options in submitit's names; SLURM warns a job 120 s before its time limit (USR2), and
    # submitit then requeues it
    params = {"job_name": exp_name, "partition": slurm.partition, "time": slurm.time, "cpus_per_task": cpus,
              "gpus_per_node": slurm.gpus or None, "mem": f"{slurm.mem_gb:g}GB",
              "array_parallelism": slurm.parallel, "signal_delay_s": 120, "stderr_to_stdout": True}
    if slurm.sbatch_only:
        print(sbatch_script(folder, len(runs), params))
        return False
    if slurm.cluster == "slurm":
        executor = submitit.SlurmExecutor(folder)
        executor.update_parameters(**params)
    else:
        executor = submitit.LocalExecutor(folder)
        executor.update_parameters(timeout_min=slurm.time, stderr_to_stdout=True)
    # the jobs import runs, common and the script from this folder, wherever they start
    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
    job_args = dataclasses.replace(args, job=dataclasses.replace(args.job, launcher="local", wait=False))
    for out in [run.out for run in runs]:  # each job takes its run's lock
        release_lock(out)
    # the jobs start with Ctrl-C ignored (the local stand-in's are processes of this terminal): a Ctrl-C of
    # --wait ends this command in its one line and leaves them running, as SLURM's jobs go on
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    with executor.batch():
        jobs = [executor.submit(ClusterRun(fn, job_args, run)) for run in runs]
    signal.signal(signal.SIGINT, handler)
    ids = sorted({job.job_id.split("_")[0] for job in jobs})  # an array: one id; the local stand-in: many
    print(f"submitted {len(jobs)} runs as {slurm.cluster} job{' array' if len(ids) == 1 else 's'} "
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
