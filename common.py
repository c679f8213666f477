"""Utilities that two or more of reacher.py, mover.py, flappy.py and mario.py share.

In the order a reader of a script meets them: the command line (tyro) and a Run; the reward
r_t = -psi(||s_{t+1} - theta(s_t)||) of the paper and ours, the contrast; demonstration files
(npz, no pickle, validated) and atomic writes; the internal models' windows and fit loop; the
ranking of what a reward pays; metrics, checkpoints to resume from, the planning and the parallel
running of the (reward, seed) runs, here or on a SLURM cluster; the figure and summary.
"""

import csv
import ctypes
import dataclasses
import fcntl
import functools
import hashlib
import importlib
import json
import math
import multiprocessing as mp
import os
import random
import shlex
import signal
import sys
import tempfile
import zipfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from queue import Empty
from typing import Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm


# ---------------------------------------------------------------------------
# Command line: each script's `Args` dataclass, parsed by tyro (CleanRL's convention), and a Run
# ---------------------------------------------------------------------------
def run_main(cls, main):
    """`python script.py ...`: parse Args, run main; a bad demo file or Ctrl-C ends in one line."""
    description = (sys.modules[cls.__module__].__doc__ or "").strip().splitlines()[0]
    args = tyro.cli(cls, description=description)  # a bad value: tyro prints why and exits with 2
    sys.stdout.reconfigure(line_buffering=True)  # `python script.py > log`: each status line when printed
    # a job started in the background of a shell inherits SIGINT ignored: `kill -INT` must still stop it
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        main(args)
    except (DemoError, OSError) as err:  # a bad file, or a folder that cannot be written
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit(
            "interrupted: finished runs are kept; the same command resumes the others from their checkpoints"
        ) from None


def check_args(args, curves):
    """The checks of the options every script has, for Args.__post_init__: 'all' becomes every curve,
    repeated curves and seeds count once, and bad values raise ValueError."""
    args.rewards = tuple(curves) if "all" in args.rewards else tuple(dict.fromkeys(args.rewards))
    args.seeds = tuple(dict.fromkeys(args.seeds))
    if not args.rewards or not args.seeds:
        raise ValueError("--rewards and --seeds need at least one value each")
    if not 0 <= min(args.seeds) <= max(args.seeds) < 2 ** 32:
        raise ValueError("--seeds must be integers from 0 to 2^32 - 1 (numpy's seed range)")
    for name in ("total_timesteps", "workers", "episode_len", "batch_size", "buffer_size", "eval_every",
                 "eval_episodes"):
        if getattr(args, name, 1) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1")
    for name in ("learning_rate", "actor_lr", "critic_lr", "tau"):
        if not getattr(args, name, 1) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive")
    if args.eval_every > args.total_timesteps:
        raise ValueError(f"--eval-every ({args.eval_every}) must be at most --total-timesteps "
                         f"({args.total_timesteps}): a run is scored at each evaluation")
    if not 0 <= getattr(args, "gamma", 0) < 1:
        raise ValueError("--gamma must be in [0, 1)")
    if args.demos and not Path(args.demos).is_file():
        raise ValueError(f"--demos {args.demos}: no such file")
    if args.device == "cuda" and not torch.cuda.is_available() and args.launcher == "local":
        raise ValueError("--device cuda: no CUDA device is available here (use --device cpu)")
    if args.wait and args.launcher != "slurm":
        raise ValueError("--wait waits for SLURM jobs: give it with --launcher slurm")
    for name in ("time", "cpus", "parallel"):
        if (getattr(args.slurm, name) or 1) < 1:
            raise ValueError(f"--slurm.{name} must be at least 1")
    if args.slurm.gpus < 0 or args.slurm.mem_gb <= 0:
        raise ValueError("--slurm.gpus must be at least 0 and --slurm.mem-gb positive")
    run_dir = Path(args.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--run-dir {run_dir}: a file, not a folder")
    existing = next(p for p in [run_dir, *run_dir.absolute().parents] if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--run-dir {run_dir}: {existing} is not a folder that can be written to")


@dataclasses.dataclass(frozen=True)
class Run:
    """One (reward, seed) training run: where it writes, the model file(s) its reward reads and the
    reward's constants from calibration (c, sigma, sigma2, zeta: whichever the curve has)."""

    reward: str
    seed: int
    out: str
    model: object = None
    calibration: dict = dataclasses.field(default_factory=dict)


def pick_device(name):
    """auto, cpu or cuda (Args refuses cuda where there is none)."""
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def seed_everything(seed):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def config_hash(*parts):
    """Short stable hash of settings, used to name cache files: a changed setting retrains."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def file_hash(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


# ---------------------------------------------------------------------------
# The paper's reward r_t = -psi(e), e = ||s_{t+1} - theta(s_t)||, and ours: the contrast of theta with a
# reference theta_0 that predicts the same target from the same input, trained the same way on uniformly
# random actions. One definition and one calibration for all four scripts.
# ---------------------------------------------------------------------------
def psi_gaussian(e, sigma):
    """The paper writes r = exp(-||.|| / 2 sigma^2) (the norm, not its square): psi = -that."""
    return -np.exp(-e / (2.0 * sigma ** 2))


def contrast_sigma2(expert_errors):
    """The one calibration rule: sigma^2 = median of theta's squared error on held-out expert
    transitions. It scales with the errors, so the reward does not depend on the state units."""
    return float(np.median(np.square(expert_errors)))


def contrast_reward(e, e0, sigma2):
    """r = k(e) - k(e_0), k(e) = exp(-e^2 / 2 sigma^2), e = theta's error, e_0 = theta_0's.

    > 0 where only theta explains s_{t+1}, about 0 where both do (a still screen, an arm at
    rest) or neither does (noise), < 0 where only theta_0 does; bounded in [-1, 1]."""
    return np.exp(-np.square(e) / (2 * sigma2)) - np.exp(-np.square(e0) / (2 * sigma2))


def log_likelihood_ratio(e, e0, sigma2):
    """The unbounded alternative, (e_0^2 - e^2) / 2 sigma^2: measured in the reward analyses only."""
    return (np.square(e0) - np.square(e)) / (2 * sigma2)


# ---------------------------------------------------------------------------
# Files: atomic writes, demonstrations (npz, no pickle) and their validation
# ---------------------------------------------------------------------------
class DemoError(ValueError):
    """A demonstration file that cannot be used; the message says why in one line."""


def atomic_write(path, write):
    """Call write(tmp_path) then rename onto `path`: readers never see a half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; give them the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_npz(path, **arrays):
    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    atomic_write(path, write)


def save_gif(path, frames, fps):
    """Frames (height, width, 3) uint8 as an animated GIF playing at `fps`, written atomically."""
    from PIL import Image  # pillow comes with matplotlib

    images = [Image.fromarray(frame) for frame in frames]
    atomic_write(path, lambda tmp: images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                                                  duration=round(1000 / fps), loop=0))


def save_torch(path, obj):
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def load_torch(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def load_demos(path, key="states", dim=None):
    """Load trajectories from an npz file as a list of float32 arrays (T_i, D).

    Accepted layouts under `key`: (E, T, D) episodes of equal length, optionally with
    `lengths` (E,) for padded episodes of unequal length, or (T, D) for one episode.
    Raises DemoError with a one-line reason for anything else.
    """
    path = Path(path)
    arr, lengths = read_npz(path, key)
    if arr.dtype.kind not in "fiu":
        raise DemoError(f"{path}: '{key}' has dtype {arr.dtype}, expected a numeric array")
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise DemoError(f"{path}: '{key}' has shape {arr.shape}, expected (episodes, steps, {dim or 'dim'})")
    if dim is not None and arr.shape[2] != dim:
        raise DemoError(f"{path}: '{key}' has {arr.shape[2]} values per step, this experiment needs {dim}")
    episodes = split_episodes(path, arr, lengths, "episode")
    if not all(np.isfinite(ep).all() for ep in episodes):  # the padding after `lengths` may hold anything
        raise DemoError(f"{path}: '{key}' contains NaN or infinite values")
    if any(np.abs(ep).max() > np.finfo(np.float32).max for ep in episodes if ep.dtype.kind == "f"):
        raise DemoError(f"{path}: '{key}' has values beyond float32's range (about 3.4e38)")
    return [ep.astype(np.float32) for ep in episodes]


def read_npz(path, key):
    """The array `key` and the optional `lengths` of an npz file (no pickle), or a DemoError."""
    if not path.is_file():
        raise DemoError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise DemoError(f"{path}: not an .npz file (a zip of .npy arrays, as numpy.savez writes)")
    try:
        with np.load(path, allow_pickle=False) as data:
            if key not in data.files:
                raise DemoError(f"{path}: no array named '{key}' (found: {', '.join(data.files) or 'none'})")
            arr = data[key]
            lengths = data["lengths"] if "lengths" in data.files else None
    except DemoError:
        raise
    except ValueError as err:
        if "pickle" in str(err):  # an object array: never unpickled
            message = f"'{key}' or 'lengths' holds Python objects; save numeric arrays"
            raise DemoError(f"{path}: {message}") from None
        raise DemoError(f"{path}: not a readable .npz file ({err})") from None
    except Exception as err:  # zip or header errors
        raise DemoError(f"{path}: not a readable .npz file ({type(err).__name__}: {err})") from None
    return arr, lengths


def load_videos(path):
    """Gameplay videos as a list of uint8 frame arrays (T_i, H, W, 3), frames only.

    An .npz holds 'frames' (E, T, H, W, 3), (T, H, W, 3) or gray (E, T, H, W) / (T, H, W),
    uint8, with optional 'lengths' (E,); a .gif or .mp4 (one episode) needs the optional
    imageio package. Raises DemoError with a one-line reason for anything else."""
    path = Path(path)
    if not path.is_file():
        raise DemoError(f"{path}: no such file")
    if path.suffix.lower() in (".gif", ".mp4", ".avi", ".mov", ".webm"):
        try:
            import imageio.v3 as iio
        except ImportError:
            raise DemoError(
                f"{path}: reading {path.suffix} videos needs imageio (pip install imageio imageio-ffmpeg), "
                "or save the frames as an .npz array"
            ) from None
        try:
            frames = np.asarray(iio.imread(path, index=None))[None]
            lengths = None
        except Exception as err:
            raise DemoError(f"{path}: not a readable video ({type(err).__name__}: {err})") from None
    else:
        frames, lengths = read_npz(path, "frames")
    if frames.dtype != np.uint8:
        raise DemoError(f"{path}: frames have dtype {frames.dtype}, expected uint8 pixels (0-255)")
    rgb = frames.ndim >= 4 and frames.shape[-1] in (3, 4)  # else gray: (T, H, W) or (E, T, H, W)
    if frames.ndim == (4 if rgb else 3):  # one episode
        frames = frames[None]
    if not rgb and frames.ndim == 4:
        frames = np.repeat(frames[..., None], 3, axis=-1)
    frames = frames[..., :3]  # RGBA (GIF): drop alpha
    if frames.ndim != 5 or frames.shape[-1] != 3:
        raise DemoError(
            f"{path}: frames have shape {frames.shape}, expected (episodes, steps, height, width, 3)"
        )
    if min(frames.shape[2:4]) < 16:
        raise DemoError(
            f"{path}: frames of {frames.shape[2]}x{frames.shape[3]} pixels are too small to be a video"
        )
    return split_episodes(path, frames, lengths, "video")


def split_episodes(path, arr, lengths, what):
    """A padded (E, T, ...) array and its optional `lengths` (E,) -> the list of E episodes (T_i, ...),
    with at least one transition among them; a DemoError says what is wrong."""
    if lengths is None:
        lengths = np.full(len(arr), arr.shape[1])
    if lengths.shape != (len(arr),) or lengths.dtype.kind not in "iu" or (lengths > arr.shape[1]).any():
        raise DemoError(f"{path}: 'lengths' must be {len(arr)} integers <= {arr.shape[1]}")
    short = np.flatnonzero(lengths < 2)
    if len(short):
        others = f" ({len(short)} such)" if len(short) > 1 else ""
        first = short[0]
        raise DemoError(f"{path}: {what} {first} has {lengths[first]} steps; each {what} needs at least 2 "
                        f"(one transition){others}")
    return [arr[i, :n] for i, n in enumerate(lengths)]


def gray_resize(rgb, size):
    """RGB (H, W, 3) of any size, or gray (H, W) -> gray (size, size) uint8, by area averaging."""
    img = (
        rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        if rgb.ndim == 3
        else rgb.astype(np.float32)
    )
    rows = _area_matrix(img.shape[0], size)
    cols = _area_matrix(img.shape[1], size)
    return np.clip(rows @ img @ cols.T + 0.5, 0, 255).astype(np.uint8)

@functools.lru_cache(maxsize=16)
def _area_matrix(n, out):
    """(out, n) weights: output pixel i averages input pixels [i n/out, (i+1) n/out)."""
    edges = np.arange(out + 1) * n / out
    lo = edges[:-1, None]
    hi = edges[1:, None]
    j = np.arange(n)[None]
    overlap = np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0, None)
    return (overlap / (n / out)).astype(np.float32)


# ---------------------------------------------------------------------------
# Internal models: sliding-window datasets and a small fit loop
# ---------------------------------------------------------------------------
def make_windows(episodes, window, inputs=None):
    """Sliding windows: X[n] = s_{t-window+1..t} (left-padded with s_0), Y[n] = s_{t+1}.

    `inputs` (optional, same shapes' episodes) lets the model read other features than
    the states it predicts (e.g. state-action pairs)."""
    xs = []
    ys = []
    for i, ep in enumerate(episodes):
        src = ep if inputs is None else inputs[i]
        padded = np.concatenate([np.repeat(src[:1], window - 1, axis=0), src], axis=0)
        idx = np.arange(len(ep) - 1)[:, None] + np.arange(window)[None, :]
        xs.append(padded[idx])
        ys.append(ep[1:])
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)


def squared_error(prediction, target):
    """The internal models' loss: the MSE, i.e. the paper's Gaussian log-likelihood up to constants."""
    return ((prediction - target) ** 2).mean()


def fit(model, x, y, epochs, batch_size=256, lr=1e-3, seed=0, desc="fit", loss_fn=squared_error):
    """Minimise loss_fn(model(x), y) with Adam over shuffled minibatches; returns each epoch's mean loss."""
    gen = torch.Generator().manual_seed(seed)
    x, y = torch.as_tensor(x), torch.as_tensor(y)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    losses = []
    for _ in tqdm(range(epochs), desc=desc, leave=False, disable=None):
        perm = torch.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x), batch_size):
            idx = perm[i:i + batch_size]
            loss = loss_fn(model(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / len(x))
    model.eval()
    return losses


# ---------------------------------------------------------------------------
# What a reward pays: expert against random transitions, and doing nothing
# ---------------------------------------------------------------------------
def auc(positive, negative):
    """P(reward of a random expert transition > that of a random other one), ties count half."""
    negative = np.sort(np.asarray(negative, dtype=float))
    positive = np.asarray(positive, dtype=float)
    below = np.searchsorted(negative, positive, side="left")
    not_above = np.searchsorted(negative, positive, side="right")
    return float((below + not_above).mean() / (2 * len(negative)))


def ranking_table(rewards, nothing="doing nothing"):
    """Markdown rows for {label: (expert, random, nothing)} per-transition rewards: the AUC of expert
    against random transitions, and where doing nothing lies between the two, as the fraction
    (nothing mean - random median) / (expert mean - random median): 0 pays it like random play, 1
    like the expert. "yes" where doing nothing earns no more than the median random transition (to 1 %
    of the expert-random gap, so that two zeros compare equal)."""
    rows = [f"| reward | AUC expert > random | expert mean | random median | {nothing} mean | {nothing}, "
            f"from random (0) to expert (1) | {nothing} <= random |", "|---|---|---|---|---|---|---|"]
    for label, (expert, random_play, still) in rewards.items():
        gap = np.mean(expert) - np.median(random_play)
        where = f"{(np.mean(still) - np.median(random_play)) / gap:.3f}" if gap > 0 else "expert below random"
        rows.append(f"| {label} | {auc(expert, random_play):.3f} | {np.mean(expert):.4g} | "
                    f"{np.median(random_play):.4g} | {np.mean(still):.4g} | {where} | "
                    f"{'yes' if np.mean(still) <= np.median(random_play) + 0.01 * abs(gap) else 'no'} |")
    return "\n".join(rows)


def contrast_analysis_rows(e, e0, sigma2):
    """The rows a reward analysis shows for a (theta, theta_0) pair, per transition set (lists of
    error arrays): the trained contrast and the forms it was chosen against."""
    llr = [log_likelihood_ratio(a, b, sigma2) for a, b in zip(e, e0)]
    return {"contrast, as trained: k(e) - k(e_0)": [contrast_reward(a, b, sigma2) for a, b in zip(e, e0)],
            "theta alone: k(e) = exp(-e^2 / 2 sigma^2)": [np.exp(-np.square(a) / (2 * sigma2)) for a in e],
            "log-likelihood ratio (e_0^2 - e^2) / 2 sigma^2": llr,
            "tanh of the log-likelihood ratio": [np.tanh(v) for v in llr]}


# ---------------------------------------------------------------------------
# Runs: one metrics CSV per (reward, seed) run, planned once, run in parallel processes with one progress bar
# ---------------------------------------------------------------------------
class MetricsLog:
    """One run's evaluations. Rows go to metrics.partial.csv as they come, and the wall-clock
    columns (`timing`) to timing.partial.csv, so that one seed gives a byte-identical metrics.csv;
    finish() renames both, and the run's config.partial.json, into place: until then the
    previous result of the run, if any, stays whole."""

    def __init__(self, run_dir, columns, timing=("sps",), resume_step=None):
        self.dir = Path(run_dir)
        self.columns = [c for c in columns if c not in timing]
        self.timing = ["step", *timing]
        self.dir.mkdir(parents=True, exist_ok=True)
        for name, cols in (("metrics", self.columns), ("timing", self.timing)):
            path = self.dir / f"{name}.partial.csv"
            rows = [cols]
            if resume_step is not None and path.exists():  # a resumed run keeps the rows of its checkpoint
                with open(path, newline="") as fh:
                    old = list(csv.reader(fh))
                rows += [r for r in old[1:] if old[0] == cols and len(r) == len(cols) and
                         float(r[0]) <= resume_step]
            atomic_write(path, lambda tmp: _write_rows(tmp, rows))

    def log(self, **row):
        """One evaluation's row; a column the row leaves out is NaN (a BC run has no losses)."""
        for name, cols in (("metrics", self.columns), ("timing", self.timing)):
            with open(self.dir / f"{name}.partial.csv", "a", newline="") as fh:
                csv.writer(fh).writerow([_fmt(row.get(c, float("nan"))) for c in cols])

    def finish(self):
        os.replace(self.dir / "timing.partial.csv", self.dir / "timing.csv")
        os.replace(self.dir / "metrics.partial.csv", self.dir / "metrics.csv")
        if (self.dir / "config.partial.json").exists():
            os.replace(self.dir / "config.partial.json", self.dir / "config.json")
        remove_checkpoint(self.dir)  # a finished run does not resume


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
    state = {"config": _config_text(out), "step": step, "values": values, "torch_rng": torch.get_rng_state(),
             "modules": {k: m.state_dict() for k, m in modules.items()},
             "rngs": {k: rng_state(g) for k, g in rngs.items()}}
    if replay is not None:
        saved = max([n for n in _replay_files(out) if n <= replay.writes], default=0)
        if replay.writes > saved:
            n = min(replay.writes - saved, replay.size)
            slots = np.arange(replay.writes - n, replay.writes) % replay.size
            save_npz(out / "replay" / f"{replay.writes}.npz", slots=slots,
                     **{k: v[slots] for k, v in vars(replay).items() if isinstance(v, np.ndarray)})
        state["replay"] = {k: v for k, v in vars(replay).items() if not isinstance(v, np.ndarray)}
    save_torch(out / "checkpoint.pt", state)


def load_checkpoint(out, modules, rngs, replay=None):
    """Restore in place what save_checkpoint wrote, if the run's settings are those of its checkpoint;
    returns (step, values), or None (no usable checkpoint: its files are removed, the run starts anew)."""
    out = Path(out)
    try:
        state = load_torch(out / "checkpoint.pt")
    except FileNotFoundError:
        state = None
    except Exception as err:  # written atomically, so only a foreign or damaged file gets here
        print(f"{out}: checkpoint.pt cannot be read ({type(err).__name__}), the run starts anew")
        state = None
    if state is None or state["config"] != _config_text(out):
        remove_checkpoint(out)
        return None
    for k, m in modules.items():
        m.load_state_dict(state["modules"][k])
    for k, g in rngs.items():
        g.bit_generator.state = state["rngs"][k]
    torch.set_rng_state(state["torch_rng"])
    if replay is not None:
        writes = state["replay"]["writes"]
        for n in sorted(_replay_files(out)):  # oldest first: a later file overwrites the slots it reuses
            if n > writes:  # written after the checkpoint, by the run that was stopped
                (out / "replay" / f"{n}.npz").unlink()
                continue
            with np.load(out / "replay" / f"{n}.npz", allow_pickle=False) as data:
                for k in data.files:
                    if k != "slots":
                        getattr(replay, k)[data["slots"]] = data[k]
        vars(replay).update(state["replay"])
    print(f"{out}: resumed from step {state['step']} (its checkpoint)")
    return state["step"], state["values"]


def remove_checkpoint(out):
    out = Path(out)
    for n in _replay_files(out):
        (out / "replay" / f"{n}.npz").unlink()
    for path in (out / "checkpoint.pt", out / "replay"):
        if path.is_dir():
            path.rmdir()
        elif path.exists():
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


def settings(args, run_control):
    """The options that change what a run computes: every Args field but `run_control`."""
    return {k: v for k, v in dataclasses.asdict(args).items() if k not in run_control}


_locks = {}  # run folder -> its lock file, held (fcntl) by the process that planned it, until that one ends


def plan_runs(exp_dir, args, run_control, model_for):
    """One Run per (reward, seed) in exp_dir/<reward>/seed<k>/, skipping runs that finished with the
    same settings (config.json) unless --force, and runs that another command is running now (their
    lock). model_for(reward, seed) -> (model, calibration). The previous result of a rerun stays
    until the new one has finished (MetricsLog.finish); --force also drops a run's checkpoint."""
    runs = []
    for name in args.rewards:
        for seed in args.seeds:
            out = Path(exp_dir) / name / f"seed{seed}"
            out.mkdir(parents=True, exist_ok=True)
            if not _lock(out):
                print(f"{name} seed {seed}: another command is running it now, skipped (give this command "
                      "again when that one has ended to plot it)")
                continue
            model, calibration = model_for(name, seed)
            config = dict(settings(args, run_control), reward=name, seed=seed, model=_model_id(model),
                          calibration=calibration)
            cfg = json.dumps(config, indent=1)
            cfg_path = out / "config.json"
            finished = (out / "metrics.csv").exists() and cfg_path.exists() and cfg_path.read_text() == cfg
            if finished and not args.force:
                print(f"{name} seed {seed}: finished earlier with the same settings, reused (--force reruns)")
                continue
            if args.force:
                remove_checkpoint(out)
            atomic_write(out / "config.partial.json", lambda tmp: Path(tmp).write_text(cfg))
            runs.append(Run(name, seed, str(out), model, calibration))
    return runs


def _lock(out):
    """Hold the run folder's lock for the rest of this process; False if another process holds it."""
    if out.resolve() in _locks:
        return True
    fh = open(out / ".lock", "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        return False
    _locks[out.resolve()] = fh
    return True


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


def sigterm_as_interrupt(*_):
    """`kill` cleans up like Ctrl-C."""
    raise KeyboardInterrupt


def one_blas_thread_per_child():
    """numpy's BLAS threads (read when a new process imports numpy) of several workers would fight
    over the cores, busy-waiting: each child process gets one."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def report_progress(steps):
    """Called by a running run every few steps; drives the parent's progress bar."""
    if _progress_queue is not None:
        _progress_queue.put(steps)


def run_parallel(fn, args, runs, workers, total_steps):
    """Run fn(args, run) for every Run in `workers` processes; returns the results in order.

    Ctrl-C stops every worker; finished runs keep their files, unfinished ones their checkpoint
    (load_checkpoint), from which the same command resumes them."""
    signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    one_blas_thread_per_child()
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()  # not a Manager: no server process to outlive a killed parent
    results = [None] * len(runs)
    bar = tqdm(total=total_steps, desc=f"{len(runs)} runs on {workers} workers", unit="step", smoothing=0.05,
               mininterval=0.1 if sys.stderr.isatty() else 30)  # a log file: one line per 30 s
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_worker, initargs=(queue,))
    futures = {pool.submit(fn, args, run): i for i, run in enumerate(runs)}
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
# On a cluster: the runs of a command as one SLURM job array, through submitit (README, "On a cluster")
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


class ClusterRun:
    """One run as a submitit job: run(train_run) of `script` in a fresh process, under the run's lock.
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
        init_worker()  # one thread, as a local run's worker (mario's train_run starts its own processes)
        module.train_run(args, self.run)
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
    folder = Path(args.run_dir).absolute() / args.exp_name / "slurm"
    # sbatch's options in submitit's names; SLURM warns a job 120 s before its time limit (USR2), and
    # submitit then requeues it
    params = {"job_name": args.exp_name, "partition": args.slurm.partition, "time": args.slurm.time,
              "cpus_per_task": cpus, "gpus_per_node": args.slurm.gpus or None,
              "mem": f"{args.slurm.mem_gb:g}GB", "array_parallelism": args.slurm.parallel,
              "signal_delay_s": 120, "stderr_to_stdout": True}
    if args.slurm.sbatch_only:
        command = f"{shlex.quote(sys.executable)} -u -m submitit.core._submit {shlex.quote(str(folder))}"
        print(submitit.slurm.slurm._make_sbatch_string(command, folder, map_count=len(runs), **params))
        return False
    if args.slurm.cluster == "slurm":
        executor = submitit.SlurmExecutor(folder)
        executor.update_parameters(**params)
    else:
        executor = submitit.LocalExecutor(folder)
        executor.update_parameters(timeout_min=args.slurm.time, stderr_to_stdout=True)
    # the jobs import the script and common from this folder, wherever they start
    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.name != "slurm"}
    fields.update(launcher="local", wait=False)
    for lock in _locks.values():  # each job takes its run's lock
        lock.close()
    _locks.clear()
    with executor.batch():
        jobs = [executor.submit(ClusterRun(script, fields, run)) for run in runs]
    ids = sorted({job.job_id.split("_")[0] for job in jobs})  # an array: one id; the local stand-in: many
    print(f"submitted {len(jobs)} runs as {args.slurm.cluster} job{' array' if len(ids) == 1 else 's'} "
          f"{', '.join(ids)}; their logs: {folder}")
    if not args.wait:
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
# Figure and summary
# ---------------------------------------------------------------------------
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042]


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
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80, format="png"))
    plt.close(fig)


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
    `wanted` (settings()), only the runs made with those settings: the others are named and left out."""
    out = {}
    for name in names:
        curves = []
        for path in sorted(Path(exp_dir, name).glob("seed*/metrics.csv")):
            config = json.loads(path.with_name("config.json").read_text()) if wanted is not None else {}
            differ = [k for k, v in (wanted or {}).items() if json.dumps(config.get(k)) != json.dumps(v)]
            if differ:
                print(f"{path.parent}: made with other settings ({', '.join(sorted(differ))}), not plotted")
            elif read_metrics(path):
                curves.append(read_metrics(path))
        if curves:
            n = min(len(c["step"]) for c in curves)
            out[name] = (curves[0]["step"][:n], np.stack([c[column][:n] for c in curves]))
    return out


def plot_and_summarise(exp_dir, runs, labels, levels, ylabel, title, lower_is_better, note="",
                       bounds=(-np.inf, np.inf)):
    """figure.png: mean learning curve and 95 % band per reward (with fewer than 3 seeds, where a
    t-interval means nothing, each seed's curve thinly instead), dashed levels; summary.md: final
    score per curve, mean +- CI and each seed's. The bands are clipped to the score's `bounds`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp_dir = Path(exp_dir)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    rows = ["| curve | final score (mean ± 95 % CI) | seeds | per seed |", "|---|---|---|---|"]
    for k, (name, (steps, scores)) in enumerate(runs.items()):
        mean, ci = mean_ci(scores)
        if len(steps) == 1:  # a level (no learning curve): behaviour cloning
            line = ax.axhline(mean[0], ls="--", lw=1.5, color=f"C{k}", label=labels.get(name, name))
            if ci[0] > 0:
                ax.axhspan(mean[0] - ci[0], mean[0] + ci[0], color=line.get_color(), alpha=0.1)
        else:
            (line,) = ax.plot(steps, mean, lw=1.8, color=f"C{k}", label=labels.get(name, name))
            if len(scores) >= 3:
                ax.fill_between(steps, np.maximum(mean - ci, bounds[0]), np.minimum(mean + ci, bounds[1]),
                                color=line.get_color(), alpha=0.2)
            elif len(scores) == 2:
                for seed_scores in scores:
                    ax.plot(steps, seed_scores, lw=0.7, alpha=0.6, color=line.get_color())
        per_seed = ", ".join(f"{s:.4g}" for s in scores[:, -1])
        rows.append(
            f"| {labels.get(name, name)} | {mean[-1]:.4f} ± {ci[-1]:.4f} | {scores.shape[0]} | {per_seed} |"
        )
    for label, value in levels.items():
        ax.axhline(value, color="gray", ls=":", lw=1)
        ax.annotate(label, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8, color="gray",
                    ha="left", va="bottom")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel + (" (lower is better)" if lower_is_better else " (higher is better)"))
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best", framealpha=0.8)
    fig.tight_layout()
    atomic_write(exp_dir / "figure.png", lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    levels_md = "".join(f"\n- {k}: {v:.4f}" for k, v in levels.items())
    text = (
        f"# {title}\n\n{note}\n\n"
        + "\n".join(rows)
        + ("\n\nReference levels:" + levels_md if levels else "")
        + "\n"
    )
    atomic_write(exp_dir / "summary.md", lambda tmp: Path(tmp).write_text(text))
    return text
