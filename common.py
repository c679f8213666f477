"""What two or more of reacher.py, mover.py, flappy.py and mario.py share of the method itself.

In the order a reader of a script meets them: seeding; the reward r_t = -psi(||s_{t+1} - theta(s_t)||)
of the paper and ours, the contrast; demonstration files (npz, no pickle, validated), atomic writes and
the one reader of each kind of file read back (a damaged file: one DamagedFile line);
the internal models' windows and fit loop; what a reward pays (AUC, the contrast's forms, the ranking
table and reward maps); GAIfO's discriminator, the state-only peer, and DAC's absorbing state. How the
runs of a figure are planned, run and resumed is runs.py's; their figure and summary, plots.py's.
"""

import csv
import functools
import json
import os
import random
import re
import shutil
import tempfile
import time
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm


def seed_everything(seed):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------------
# The paper's reward r_t = -psi(e), e = ||s_{t+1} - theta(s_t)||, with psi Gaussian (the Mover's and Flappy
# Bird's; the Reacher's tanh and Mario's hinge are in their scripts), and ours: the contrast of theta with a
# reference theta_0 that predicts the same target from the same input, trained the same way on uniformly
# random actions. One definition and one calibration for all four scripts.
# ---------------------------------------------------------------------------
def gaussian_reward(e, sigma):
    """psi Gaussian, the paper's (10)-(11), (14): r = exp(-e / 2 sigma^2) (the paper writes the norm, not
    its square)."""
    return np.exp(-e / (2.0 * sigma ** 2))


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
    """Call write(tmp_path) then rename onto `path`: readers never see a half file. The temporary file,
    .<name>.<pid>-p<...>.tmp beside it, names its writer: what a killed one left goes at the next write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)
    if path.is_dir() and not path.is_symlink():  # a folder in its place: damage, as a flipped byte
        print(f"{path}: a folder where a file belongs, removed")
        shutil.rmtree(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-p", suffix=".tmp")
    os.close(fd)
    try:
        try:
            write(tmp)
        except (OSError, RuntimeError) as err:
            if isinstance(err, RuntimeError) and "inline_container" not in str(err):
                raise  # only torch.save's write failure (a full disk) is a RuntimeError that names no file
            raise OSError(f"{path}: could not be written ({type(err).__name__}: {err}); is the disk "
                          "full?") from None
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; give them the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def remove_stale_temporaries(folder, name=""):
    """Remove the temporary files of atomic_write (of one file's name, or all) that a writer killed while it
    wrote left in a folder: those whose process is gone, and those that name none. Where a process cannot be
    asked about without a signal (Windows), only the latter."""
    for tmp in Path(folder).glob(f".{name}*.tmp"):
        writer = re.search(r"\.(\d+)-p\w*\.tmp$", tmp.name)
        if writer and (os.name == "nt" or _alive(int(writer.group(1)))):
            continue
        try:
            tmp.unlink()
        except OSError:  # removed by another command meanwhile, or not a file
            pass


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def save_npz(path, **arrays):
    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    atomic_write(path, write)


def save_torch(path, obj):
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def model_file(model, **init):
    """What a model's file holds: the keyword arguments that build it again (numbers and lists, its data's
    statistics among them) and its weights."""
    plain = {k: v.tolist() if isinstance(v, (np.ndarray, torch.Tensor)) else v for k, v in init.items()}
    return {"init": plain, "state": model.state_dict()}


def load_model(path, cls):
    """The model that a model_file at path holds: cls(**its init arguments), its weights, in eval mode. A
    file of another version of the class (other arguments, other weights) is named, with what to do."""
    saved = read_pt(path)
    try:
        model = cls(**saved["init"])
        model.load_state_dict(saved["state"])
    except (TypeError, KeyError, RuntimeError) as err:
        why = f"{type(err).__name__}: {str(err).splitlines()[0][:120]}"
        raise DemoError(f"{path}: not a {cls.__name__} of this version ({why}); delete it and the command "
                        "builds it again") from None
    return model.eval()


def load_demos(path, key="states", dim=None):
    """Load trajectories from an npz file as a list of float32 arrays (T_i, D).

    Accepted layouts under `key`: (E, T, D) episodes of equal length, optionally with
    `lengths` (E,) for padded episodes of unequal length, or (T, D) for one episode.
    Raises DemoError with a one-line reason for anything else.
    """
    path = Path(path)
    arr, lengths = _demo_arrays(path, key)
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
    return moving([ep.astype(np.float32) for ep in episodes], path, f"'{key}'")


def moving(episodes, path, what):
    """The episodes, unless none of them ever changes from one step to the next: such demonstrations are
    one transition, a state to itself, and no model learns anything from them (a DemoError)."""
    if all((ep == ep[:1]).all() for ep in episodes):
        raise DemoError(f"{path}: {what} never change within an episode (every transition is a state to "
                        "itself): an internal model learns nothing from them")
    return episodes


def _require_file(path):
    """A DemoError unless path is a file: "no such file", or "a folder, not a file"."""
    if not path.is_file():
        raise DemoError(f"{path}: {'a folder, not a file' if path.is_dir() else 'no such file'}")


def _demo_arrays(path, key):
    """The array `key` of a demonstration file and its optional `lengths` (read_npz), or a DemoError."""
    _require_file(path)
    if not zipfile.is_zipfile(path):
        raise DemoError(f"{path}: not an .npz file (a zip of .npy arrays, as numpy.savez writes)")
    arrays = read_npz(path, (key, "lengths"))
    if key not in arrays:
        raise DemoError(f"{path}: no array named '{key}' (found: {', '.join(npz_names(path)) or 'none'})")
    return arrays[key], arrays.get("lengths")


def load_videos(path):
    """Gameplay videos as a list of uint8 frame arrays (T_i, H, W, 3), frames only.

    An .npz holds 'frames' (E, T, H, W, 3), (T, H, W, 3) or gray (E, T, H, W) / (T, H, W),
    uint8, with optional 'lengths' (E,): of padded episodes, or of episodes one after another in
    (T, H, W, 3) frames (a recorder's layout); a .gif or .mp4 (one episode) needs the optional
    imageio package. Raises DemoError with a one-line reason for anything else."""
    path = Path(path)
    _require_file(path)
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
        frames, lengths = _demo_arrays(path, "frames")
    if frames.dtype != np.uint8:
        raise DemoError(f"{path}: frames have dtype {frames.dtype}, expected uint8 pixels (0-255)")
    rgb = frames.ndim >= 4 and frames.shape[-1] in (3, 4)  # else gray: (T, H, W) or (E, T, H, W)
    # a recorder's layout: the episodes one after another, split by their lengths
    if frames.ndim == (4 if rgb else 3) and lengths is not None:
        if lengths.ndim != 1 or lengths.dtype.kind not in "iu" or lengths.sum() != len(frames):
            raise DemoError(f"{path}: frames {frames.shape} of episodes one after another need 'lengths' "
                            f"that sum to {len(frames)}, got {lengths.shape} summing to {lengths.sum()}; or "
                            "give frames (episodes, steps, height, width, 3) with one length an episode")
        episodes = np.split(frames, np.cumsum(lengths)[:-1])
        lengths = np.array([len(e) for e in episodes])
        frames = pad_episodes(episodes)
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
    return moving(split_episodes(path, frames, lengths, "video"), path, "the frames")


# ---------------------------------------------------------------------------
# Reading files back: one reader per kind (text, csv, json, pt, npz). Whatever a damaged file raises (unicode,
# csv, json, zipfile, zlib, numpy, torch) becomes one DamagedFile that names it in a line; the caller
# recovers (a cache file is made again, a run starts anew or runs again) or, for a user's file, the command
# stops in that line. A missing file raises FileNotFoundError, as open() does.
# ---------------------------------------------------------------------------
class DamagedFile(DemoError):
    """A file that is there and does not read as its kind: cut, bytes changed, another format."""


def _reader(kind):
    def wrap(read):
        @functools.wraps(read)
        def reader(path, *args):
            try:
                return read(Path(path), *args)
            except (FileNotFoundError, IsADirectoryError, DamagedFile):
                raise
            except Exception as err:
                why = str(err).strip().splitlines()[0][:160] if str(err).strip() else type(err).__name__
                if "Object arrays" in why:  # an object array is a pickle: never read
                    raise DamagedFile(f"{path}: holds Python objects; save numeric arrays") from None
                raise DamagedFile(f"{path}: damaged, it does not read as {kind} ({type(err).__name__}: "
                                  f"{why})") from None
        return reader
    return wrap


@_reader("UTF-8 text")
def read_text(path):
    return path.read_bytes().decode()


@_reader("csv")
def read_csv(path):
    """Its rows, each a list of strings."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))


@_reader("json")
def read_json(path):
    return json.loads(path.read_bytes().decode())


@_reader("a torch file")
def read_pt(path):
    """torch.load with weights only (no pickle of objects), once every member's checksum holds: torch reads
    a weight whose bytes changed as it is."""
    with zipfile.ZipFile(path) as archive:
        bad = archive.testzip()
    if bad is not None:
        raise ValueError(f"{bad} fails its checksum")
    with warnings.catch_warnings():  # garbage read as a pickle makes torch warn about its protocol
        warnings.simplefilter("ignore")
        return torch.load(path, map_location="cpu", weights_only=True)


@_reader("npz")
def read_npz(path, names=None):
    """{name: array} of an .npz: all its arrays, or those of `names` that it holds (each decompressed once),
    numbers only."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if names is None or k in names}
    for name, array in arrays.items():
        if not isinstance(array, np.ndarray):  # numpy gives a member that is not .npy as its bytes
            raise ValueError(f"'{name}' is not a .npy array (as numpy.savez writes)")
    return arrays


@_reader("npz")
def npz_names(path):
    with zipfile.ZipFile(path) as archive:
        return [n.removesuffix(".npy") for n in archive.namelist()]


def read_if_whole(read, path, default=None):
    """read(path) (one of the readers above), or `default` where the file is missing or damaged: for a file
    that its caller makes again."""
    try:
        return read(path)
    except (FileNotFoundError, DamagedFile):
        return default


def save_gif(path, frames, fps):
    """Frames (height, width, 3) uint8 as an animated GIF playing at `fps`, written atomically."""
    from PIL import Image  # pillow comes with matplotlib

    images = [Image.fromarray(frame) for frame in frames]

    def write(tmp):
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                       loop=0)
    atomic_write(path, write)


def pad_episodes(episodes, n=None):
    """Arrays of unequal length, one an episode, zero-padded to n steps (the longest) and stacked: with
    their `lengths`, what save_npz writes for a demo or cache file and split_episodes splits again."""
    n = max(len(e) for e in episodes) if n is None else n
    return np.stack([np.pad(e, [(0, n - len(e))] + [(0, 0)] * (e.ndim - 1)) for e in episodes])


def split_episodes(path, arr, lengths, what):
    """A padded (E, T, ...) array and its optional `lengths` (E,) -> the list of E episodes (T_i, ...),
    with at least one transition among them; a DemoError says what is wrong."""
    if len(arr) == 0:
        raise DemoError(f"{path}: no {what}s in it (an array of 0)")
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
    img = rgb.astype(np.float32)
    if rgb.ndim == 3:
        img = img @ np.array([0.299, 0.587, 0.114], np.float32)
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


def fit_model(name, model, init, x, y, epochs, **fit_args):
    """Train one model of step 1 of Algorithm 1 (fit), say so in a line; returns its file (model_file)."""
    start = time.time()
    losses = fit(model, x, y, epochs, desc=f"train {name}", **fit_args)
    if not np.isfinite(losses[-1]):
        raise DemoError(f"{name}: its training loss is {losses[-1]}, not a number: are the demonstrations' "
                        "values of a sensible size?")
    print(f"{name}: trained on {len(x)} samples in {time.time() - start:.0f} s, final loss {losses[-1]:.5f}")
    return model_file(model, **init)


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


def write_reward_analysis(exp_dir, title, setting, rewards, nothing):
    """reward_analysis.md, printed too: what was played (`setting`), then the ranking table of what each
    reward pays (`nothing`: the name of the do-nothing play). Returns `rewards`."""
    table = ranking_table(rewards, nothing)
    text = f"# {title}: what each internal-model reward pays\n\n{setting}\n\n{table}\n"
    atomic_write(Path(exp_dir) / "reward_analysis.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    return rewards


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


# ---------------------------------------------------------------------------
# GAIfO (Torabi, Warnell, Stone 2018), the state-only peer: a discriminator D of transitions (s_t, s_{t+1})
# ---------------------------------------------------------------------------
def discriminator_loss(d, expert, agent, mix, gp_weight=10.0):
    """GAIfO's loss of D, whose output is the logit of "an expert transition": the cross-entropy of expert
    transitions (label 1) and the agent's own (label 0), plus the gradient penalty of WGAN-GP, weight
    gp_weight (DAC's: 10, Kostrikov et al. 2019), at the points mix * expert + (1 - mix) * agent. expert,
    agent: tuples of the tensors D reads, one row per transition; mix: (rows,) numbers in [0, 1] from the
    run's RNG. Returns the loss, D's accuracy on the batch (the share of expert transitions it calls
    expert, logit > 0, and of the agent's it calls the agent's) and D's logits of the agent's, detached."""
    expert_logit = d(*expert)
    agent_logit = d(*agent)
    loss = (F.binary_cross_entropy_with_logits(expert_logit, torch.ones_like(expert_logit))
            + F.binary_cross_entropy_with_logits(agent_logit, torch.zeros_like(agent_logit)))
    accuracy = torch.stack([(expert_logit > 0).float().mean(), (agent_logit < 0).float().mean()]).detach()
    if gp_weight == 0:  # no penalty: none of its second-order gradients
        return loss, accuracy, agent_logit.detach()
    mixed = []
    for e, a in zip(expert, agent):
        w = torch.as_tensor(mix, dtype=torch.float32, device=e.device).view(-1, *[1] * (e.dim() - 1))
        mixed.append((w * e.float() + (1 - w) * a.float()).requires_grad_(True))
    grads = torch.autograd.grad(d(*mixed).sum(), mixed, create_graph=True)
    norm = torch.cat([g.flatten(1) for g in grads], 1).norm(dim=1)
    return loss + gp_weight * ((norm - 1) ** 2).mean(), accuracy, agent_logit.detach()


GAIFO_LR = 1e-3  # the learning rate of D's Adam (DAC; docs/state_only.md)


class GAIfO:
    """GAIfO's discriminator D (a network of the script's, its output a logit) with its Adam (`opt`: another,
    such as mario.py's, whose state its A3C workers share) and its expert transitions (a tuple of tensors,
    one row each, on D's device). reward(): the current D's log D - log(1 - D), i.e. its logit; update():
    one step of D on a batch of the agent's own transitions against as many expert ones. An off-policy
    learner asks the reward of each replayed batch (Discriminator-Actor-Critic), an on-policy one that of
    each rollout. `accuracy`: D's on the batch of its last step (expert, agent), the `columns` of metrics.csv
    that a GAIfO run adds (runs.RunLog)."""

    columns = ("d_expert_acc", "d_agent_acc")

    def __init__(self, d, expert, gp_weight=10.0, opt=None):
        self.d = d
        self.expert = expert
        self.gp_weight = gp_weight
        self.opt = opt or torch.optim.Adam(d.parameters(), lr=GAIFO_LR)
        self.device = expert[0].device
        self.accuracy = torch.full((2,), float("nan"))

    def reward(self, *transition):
        """D's logit of each transition (numpy arrays or tensors), without gradient."""
        with torch.no_grad():
            return self.d(*(torch.as_tensor(v, device=self.device) for v in transition))

    def update(self, agent, rng):
        """One Adam step of D: `agent` the batch of the agent's transitions, rng the run's numpy Generator
        (which expert transitions, where the penalty's points lie). Returns D's logit of each of the agent's
        transitions before the step, without gradient: what relabel pays them."""
        idx = torch.as_tensor(rng.integers(0, len(self.expert[0]), len(agent[0])), device=self.device)
        expert = tuple(v[idx] for v in self.expert)
        mix = rng.random(len(agent[0]))  # where the gradient penalty is taken, between expert and agent
        loss, self.accuracy, agent_logit = discriminator_loss(self.d, expert, agent, mix, self.gp_weight)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return agent_logit

    def relabel(self, *transition, rng):
        """A replayed batch's reward from the current D, then D's step on that batch (an off-policy learner's
        form, Discriminator-Actor-Critic's): one pass of D over the batch serves both."""
        return self.update(transition, rng)

    def modules(self):
        """What a run's checkpoint saves of it: D and its Adam."""
        return dict(d=self.d, d_opt=self.opt)


def with_absorbing(expert, ends, pair):
    """The expert's transitions with DAC's two absorbing ones after each episode that ended before its time
    limit: pair(s_T, s_a) and pair(s_a, s_a), s_a the all-zero state (AbsorbingState). expert: the tuple of
    tensors D reads, a row per transition; ends: a tensor of those episodes' last states s_T, a row each;
    pair(s, s_next): the script's transitions as D reads them, a tuple like expert."""
    if len(ends) == 0:
        return expert
    zero = torch.zeros_like(ends)
    return tuple(torch.cat(rows) for rows in zip(expert, pair(ends, zero), pair(zero, zero)))


class AbsorbingState(gym.Wrapper):
    """DAC's absorbing state (Kostrikov et al. 2019) for a reward learnt from the expert's transitions. An
    episode that ends before its time limit (a crash, a collision, a lost life) does not end there: its last
    step leads to the absorbing state s_a, the all-zero observation, and one more step, whatever the action,
    leads from s_a to s_a; then the episode is cut (truncated). The learner stores both transitions as
    ones it bootstraps through (not "done"), so that the value of an end is what D pays at s_a for ever
    after, r(s_a, s_a) / (1 - gamma): an end is worth what D pays for it, not the end of the losses. D
    scores the transitions into s_a like any other (the expert's own ends: with_absorbing). No real
    observation of these tasks is all zeros (the Mover's holds its obstacle's place, in 0.3-0.7 of the
    arena; a frame holds the ground or the sky: tests), so s_a needs no indicator of its own, as DAC's does
    in MuJoCo. An episode cut at its time limit is cut as before."""

    def reset(self, **kwargs):
        self.absorbed = False
        return self.env.reset(**kwargs)

    def step(self, action):
        if self.absorbed:  # (s_a, s_a), then the cut
            return self.absorbing(), 0.0, False, True, {}
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:  # (s_T-1, s_a): the episode goes on, to the self-loop
            self.absorbed = True
            return self.absorbing(), reward, False, False, info
        return obs, reward, terminated, truncated, info

    def absorbing(self):
        return np.zeros(self.observation_space.shape, self.observation_space.dtype)
