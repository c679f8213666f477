"""Flappy Bird from pixels: DQN rewarded by an internal model of the bird's next position.

Kimura, Chaudhury, Tachibana, Dasgupta (2018), "Internal Model from Observations for
Reward Shaping", Section "Flappy Bird" and its figure "Performance for Flappy Bird".
`python flappy.py` generates 10 expert videos, trains the internal model on them, then
trains DQN on the game reward and on the proposed reward, and behaviour cloning, and
writes runs/flappy/figure.png and runs/flappy/summary.md. docs/flappy.md explains the curves.

How this file runs (its sections are in this order): 1. `main`: the expert's videos, frames
only (`expert_data`; videos given with --demos are redrawn as this game draws: `redraw`);
2. `train_models`: Algorithm 1, step 1, theta' from the frames to the bird's next height
(cached); 3. `runs.launch` -> `train_curve` for each (curve, seed)
-> `train_run`: step 2, DQN on the reward r_t of `ShapedReward` (equations (12), (13));
4. the figure. "Beyond the paper", after `main`: the redraw of another renderer's videos, the
contrast's theta_0, the reward analysis and series, GAIfO, BCO and the GIF.
"""

import copy
import functools
import os
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, ClassVar, Literal, get_args

# torch's OpenMP threads sleep while they wait, not spin, and numpy's BLAS keeps to one thread: beside
# other work the fits and frame resizing stay fast, and no number changes (benchmarks/README.md,
# "Threads"). Read when torch and numpy load: set first.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
import plots
import runs

Curve = Literal["bc", "game", "proposed", "contrast", "gaifo", "bco"]
CURVES = get_args(Curve)
LABELS = {"game": "game reward (12)", "proposed": "proposed, next bird position (13)",
          "bc": "behaviour cloning, 10 demos", "contrast": "contrast: theta vs random-play theta_0",
          "gaifo": "GAIfO, state-only peer", "bco": "BCO, state-only peer"}
STATE_ONLY = ("proposed", "contrast", "gaifo", "bco")  # the methods that learn from expert frames alone


# ---------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------
@dataclass
class Args:
    preset: runs.Preset = "default"
    """starting settings, which any other flag overrides: smoke (seconds: the tests' run), lab (minutes:
    README, "Presets"), default (the figure), paper (the paper's settings where this script deviates)"""
    exp_name: str = "flappy"
    """experiment name: outputs go to <run-dir>/<exp-name>/"""
    rewards: tuple[Curve | Literal["all"], ...] = ("all",)
    """curves to train, or all"""
    seeds: tuple[int, ...] = (1,)
    """seeds; each (reward, seed) is one independent run"""
    total_timesteps: int = 100_000
    """environment steps per DQN run (the paper's budget is not stated; see docs/flappy.md)"""
    demos: str = ""
    """gameplay videos instead of the generated ones: .npz, .gif or .mp4 (benchmarks/README.md)"""
    # environment
    episode_len: int = 1000
    """steps per episode at most (paper: 1000)"""
    # demonstrations
    n_demos: int = 10
    """expert episodes (paper: 10)"""
    # internal model
    model_epochs: int = 30
    """training epochs of the internal model"""
    sigma: float = 0.02
    """sigma of the Gaussian reward, in fractions of the screen height (paper: 0.02)"""
    squared_error: bool = True
    """the Gaussian of the squared error (--no-squared-error: of the error, as printed; docs/flappy.md)"""
    # behaviour cloning
    bc_epochs: int = 10
    """training epochs of behaviour cloning"""
    # state-only peers
    gaifo_gp: float = 10.0
    """weight of the gradient penalty on GAIfO's discriminator (DAC: 10; also the largest that leaves D
    separating here, benchmarks/gaifo_penalty.py)"""
    curve_options: ClassVar = {"gaifo": ("gaifo_gp",)}  # in GAIfO's config.json alone (runs.settings)
    # DQN
    gamma: float = 0.99
    """discount factor (Keras-FlappyBird: 0.99)"""
    learning_rate: float = 1e-4
    """Adam learning rate (Keras-FlappyBird: 1e-4)"""
    batch_size: int = 32
    """replay minibatch (paper: 256, at 0.26 s an update on one core; see docs/flappy.md)"""
    train_frequency: int = 4
    """environment steps between updates (paper: 1)"""
    buffer_size: int = 200_000
    """replay memory in steps; frames are stored once, uint8: 6.4 kB a step (paper: 2M steps)"""
    target_update: int = 100
    """steps between copies of the Q-network into the target network (paper: 100)"""
    learning_starts: int = 3200
    """steps before learning starts (Keras-FlappyBird: 3200)"""
    start_e: float = 0.1
    """initial exploration epsilon (Keras-FlappyBird: 0.1)"""
    end_e: float = 0.0001
    """final exploration epsilon (Keras-FlappyBird: 0.0001)"""
    exploration_fraction: float = 0.5
    """fraction of total-timesteps over which epsilon decays (Keras-FlappyBird: 3M frames)"""
    # evaluation
    eval_every: int = 10_000
    """environment steps between greedy evaluations"""
    eval_episodes: int = 10
    """fixed-seed episodes per evaluation"""
    job: Annotated[runs.RunOptions, runs.RUN_FLAGS] = field(default_factory=runs.RunOptions)
    """how the runs are run (runs.RunOptions): the same flags in every script"""

    def __post_init__(self):
        runs.check_run_options(self, CURVES)
        at_least_1 = ("episode_len", "batch_size", "buffer_size", "eval_episodes", "n_demos", "model_epochs",
                      "bc_epochs", "train_frequency", "target_update")
        runs.check_ranges(self, at_least_1, positive=("learning_rate", "sigma"),
                          at_least_0=("learning_starts",))
        if not (0 <= self.end_e <= 1 and 0 <= self.start_e <= 1 and 0 < self.exploration_fraction <= 1):
            raise ValueError("--start-e and --end-e must be in [0, 1], --exploration-fraction in (0, 1]")


# --preset: named starting points (README, "Presets"); a flag given on the command line overrides them.
PRESETS = {
    "smoke": dict(total_timesteps=200, learning_starts=150, eval_every=100, eval_episodes=1, episode_len=80,
                  n_demos=2, model_epochs=1, bc_epochs=1, batch_size=8),
    "lab": dict(rewards=("game", "proposed"), n_demos=4, model_epochs=10, total_timesteps=6000,
                learning_starts=1000, eval_every=3000, eval_episodes=3),
    "default": {},
    # the printed psi, exp(-e / 2 sigma^2); its batch 256 a step would take 7 hours a run (docs/flappy.md)
    "paper": dict(squared_error=False),
}


# ---------------------------------------------------------------------------
# Environment: Flappy Bird with the original game's physics, drawn with numpy
# ---------------------------------------------------------------------------
# Constants of the original game (FlapPyBird, as wrapped by Keras-FlappyBird): pixels and steps.
WIDTH = 288
HEIGHT = 512
GROUND_Y = 0.79 * 512
BIRD_X = 57
BIRD_W = 34
BIRD_H = 24
PIPE_W = 52
PIPE_H = 320
GAP = 100
PIPE_SPEED = 4
GRAVITY = 1
FLAP_SPEED = -9
MAX_FALL = 10
GAP_TOPS = [20 + 10 * k + int(GROUND_Y * 0.2) for k in range(8)]  # the upper pipe ends at one of these
OBS_SIZE = 80
STACK = 4
PIPE_RGB = (84, 192, 44)  # on black
BIRD_RGB = (250, 200, 40)
GROUND_RGB = (222, 216, 149)


def bird_step(y, vel, flap):
    """The bird's (y, speed) one step later: the game's own update."""
    if flap and y > -2 * BIRD_H:
        vel = FLAP_SPEED
    elif vel < MAX_FALL:
        vel += GRAVITY
    return max(0.0, y + min(vel, GROUND_Y - y - BIRD_H)), vel


def collides(y, pipes, t):
    """The ground, or a pipe's rectangle overlapping the bird's (the original also checks the
    sprites' masks), with the pipes moved on t steps (t > 0: the expert's look-ahead)."""
    if y + BIRD_H >= GROUND_Y - 1:
        return True
    for x, gap_top in pipes:
        x -= PIPE_SPEED * t
        if x < BIRD_X + BIRD_W and BIRD_X < x + PIPE_W and not gap_top <= y <= gap_top + GAP - BIRD_H:
            return True
    return False


class FlappyBirdEnv(gym.Env):
    """Observation: the last 4 frames, gray 80x80 uint8 (a reset repeats the first frame).

    Action 1 flaps (vertical speed -9), 0 lets gravity act. The env's own reward is the
    paper's game reward (12); info has the bird's true position (for tests and the
    scores, never for the proposed reward) and the pipes passed. The frame is the
    288x512 RGB screen of the original game, black background as in Keras-FlappyBird."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode="rgb_array"):
        self.observation_space = gym.spaces.Box(0, 255, (STACK, OBS_SIZE, OBS_SIZE), dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(2)
        self.render_mode = render_mode
        self._background = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        self._background[int(GROUND_Y):] = GROUND_RGB

    def _new_pipe(self, x):
        return [float(x), GAP_TOPS[self.np_random.integers(len(GAP_TOPS))]]

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.y = float(int((HEIGHT - BIRD_H) / 2))
        self.vel = 0.0
        self.pipes_passed = 0
        self.steps = 0
        self.pipes = [self._new_pipe(WIDTH), self._new_pipe(WIDTH * 1.5)]
        frame = common.gray_resize(self._draw(), OBS_SIZE)
        self.frames = deque([frame] * STACK, maxlen=STACK)
        return np.stack(self.frames), self._info()

    def _info(self):
        return {"bird_y": self.y, "pipes_passed": self.pipes_passed, "pipes": [tuple(p) for p in self.pipes]}

    def step(self, action):
        """One frame of the original game loop: flap, score, gravity, move, collide."""
        reward = 0.1
        for x, _ in self.pipes:
            if x + PIPE_W / 2 <= BIRD_X + BIRD_W / 2 < x + PIPE_W / 2 + PIPE_SPEED:
                self.pipes_passed += 1
                reward = 1.0
        self.y, self.vel = bird_step(self.y, self.vel, action)
        for pipe in self.pipes:
            pipe[0] -= PIPE_SPEED
        if 0 < self.pipes[0][0] < 5:
            self.pipes.append(self._new_pipe(WIDTH + 10))
        if self.pipes[0][0] < -PIPE_W:
            self.pipes.pop(0)
        crashed = collides(self.y, self.pipes, 0)
        self.steps += 1
        self.frames.append(common.gray_resize(self._draw(), OBS_SIZE))
        return np.stack(self.frames), -1.0 if crashed else reward, crashed, False, self._info()

    def _draw(self):
        frame = self._background.copy()
        ground = int(GROUND_Y)
        for x, gap_top in self.pipes:
            x0 = max(int(round(x)), 0)
            x1 = min(int(round(x)) + PIPE_W, WIDTH)
            if x1 > x0:
                frame[max(gap_top - PIPE_H, 0):gap_top, x0:x1] = PIPE_RGB
                frame[gap_top + GAP:ground, x0:x1] = PIPE_RGB
        y = int(round(self.y))
        frame[y:y + BIRD_H, BIRD_X:BIRD_X + BIRD_W] = BIRD_RGB
        self.frame = frame
        return frame

    def render(self):
        return self.frame


def bird_position(rgb):
    """The bird's centre height as a fraction of the screen height, found by image processing:
    the mean row of yellow pixels (red and green high, blue low: no pipe, sky or ground is)
    in the column band where the bird flies, above the ground. NaN where none are seen."""
    rows = bird_rows(rgb)
    return (rows.mean() + 0.5) / len(rgb) if len(rows) else float("nan")


def bird_rows(rgb):
    """The rows of the yellow pixels in the column band where the bird flies, above the ground."""
    h, w = rgb.shape[:2]
    band = rgb[:int(h * GROUND_Y / HEIGHT), int(w * 0.15):int(w * 0.36)].astype(np.int16)
    return np.nonzero(is_yellow(band))[0]


def is_yellow(pixels):
    """The bird's yellow: red and green high, blue low (no pipe, sky or ground is); pixels signed (..., 3)."""
    r = pixels[..., 0]
    g = pixels[..., 1]
    b = pixels[..., 2]
    return (r > 170) & (g > 120) & (b < 110) & (r - b > 100)


gym.register("InternalModelFlappyBird-v0", entry_point=FlappyBirdEnv, max_episode_steps=1000)


# ---------------------------------------------------------------------------
# Expert demonstrations: a look-ahead player, recorded as videos (frames only)
# ---------------------------------------------------------------------------
class LookAheadExpert:
    """Flaps when the bird would sink below the next gap's bottom minus `margin`, unless a
    depth-first search over the next `horizon` steps (the game's physics, visible pipes)
    finds that this leads to a crash that the other action avoids."""

    def __init__(self, margin=12, horizon=40):
        self.margin = margin
        self.horizon = horizon

    def preferred(self, y, vel, pipes, t):
        gap_top = next((g for x, g in pipes if x - PIPE_SPEED * t + PIPE_W > BIRD_X), pipes[-1][1])
        return int(y + BIRD_H + min(vel + GRAVITY, MAX_FALL) > gap_top + GAP - self.margin)

    def __call__(self, env):
        pipes = tuple(tuple(p) for p in env.pipes)

        @functools.lru_cache(maxsize=None)
        def survives(t, y, vel):
            if t == self.horizon:
                return True
            first = self.preferred(y, vel, pipes, t)
            return any(not collides(ny, pipes, t + 1) and survives(t + 1, ny, nv)
                       for ny, nv in (bird_step(y, vel, a) for a in (first, 1 - first)))

        first = self.preferred(env.y, env.vel, pipes, 0)
        for action in (first, 1 - first):
            y, vel = bird_step(env.y, env.vel, action)
            if not collides(y, pipes, 1) and survives(1, y, vel):
                return action
        return first


VIDEO_SCALE = 2  # the generated videos are the 288x512 screen at half size (144x256), RGB


def video_frame(frame):
    """The 288x512 screen at the videos' half size: each 2 x 2 block's mean, rounded (four strided sums: the
    bytes of `reshape(...).mean((1, 3))`, six times quicker)."""
    f = frame.astype(np.uint16)
    return ((f[0::2, 0::2] + f[1::2, 0::2] + f[0::2, 1::2] + f[1::2, 1::2]) / 4).round().astype(np.uint8)


def generate_demos(args, seed=12345):
    """Expert videos: frames (E, T+1, 256, 144, 3) uint8, lengths (E,), and the actions
    (E, T) that only behaviour cloning reads."""
    env = FlappyBirdEnv()
    expert = LookAheadExpert()
    T = args.episode_len
    h = HEIGHT // VIDEO_SCALE
    w = WIDTH // VIDEO_SCALE
    frames = np.zeros((args.n_demos, T + 1, h, w, 3), np.uint8)
    actions = np.zeros((args.n_demos, T), np.int64)
    lengths = np.zeros(args.n_demos, np.int64)
    steps = []
    for i in range(args.n_demos):
        env.reset(seed=seed + i)
        frames[i, 0] = video_frame(env.render())
        for t in range(T):
            actions[i, t] = expert(env)
            *_, crashed, _, _ = env.step(actions[i, t])
            frames[i, t + 1] = video_frame(env.render())
            if crashed:
                break
        lengths[i] = t + 2
        steps.append((t + 1, env.pipes_passed, crashed))
    return frames, lengths, actions, steps


def random_play(args, n_transitions, seed, flap_probability):
    """Videos (half-size RGB, as the expert's) of flapping at random with this probability: 0.5 is
    uniformly random flapping (theta_0's data: no expert), 0 is never flapping; as many episodes
    as hold n_transitions transitions."""
    env = FlappyBirdEnv()
    rng = np.random.default_rng(seed)
    videos = []
    while sum(len(v) - 1 for v in videos) < n_transitions:
        env.reset(seed=seed + len(videos))
        frames = [video_frame(env.render())]
        for _ in range(args.episode_len):
            crashed = env.step(int(rng.random() < flap_probability))[2]
            frames.append(video_frame(env.render()))
            if crashed:
                break
        videos.append(np.stack(frames))
    return videos


def process_videos(episodes, actions=None, source="demos"):
    """Videos -> what the method reads: gray 80x80 frames and the bird's height per frame,
    found by image processing (bird_position), gaps up to 5 % of frames filled in."""
    gray = []
    heights = []
    for k, video in enumerate(episodes):
        speed = pipe_speed(video)  # the most telling check first: the pipes show another rate or a mirror
        if speed is not None and not 0.6 <= speed / PIPE_SPEED <= 1.5:
            raise common.DemoError(
                f"{source}: video {k}: its pipes move {abs(speed):.0f} px a frame to the "
                f"{'left' if speed > 0 else 'right'}, the game's {PIPE_SPEED} to the left: "
                + ("a mirrored video?" if speed < 0 else "a video of another frame rate (every other frame "
                   "kept?) would teach theta' other speeds; give one frame a game step"))
        y = np.array([bird_position(f) for f in video])
        missing = np.isnan(y)
        if missing.mean() > 0.05:
            raise common.DemoError(
                f"{source}: video {k}: no bird found in {missing.sum()} of {len(y)} frames "
                "(yellow pixels where the bird flies): is it a Flappy Bird video?"
            )
        # the yellow must be one bird: rows within about its height, moving as the game's physics allow
        spread = []  # of the yellow rows, in screen heights
        for frame in video:
            rows = bird_rows(frame)
            spread.append(np.ptp(rows) / len(frame) if len(rows) else 0.0)
        not_bird = (np.array(spread) > 2 * BIRD_H / HEIGHT).mean()
        if not_bird > 0.05:
            raise common.DemoError(
                f"{source}: video {k}: the yellow found spreads over more rows than one bird's in "
                f"{not_bird:.0%} of the frames (over 5 % is refused): is it a Flappy Bird video?")
        jump = np.abs(np.diff(y[~missing])) if (~missing).sum() > 1 else np.zeros(1)
        if jump.max() > 2 * max(MAX_FALL, -FLAP_SPEED) / HEIGHT:
            raise common.DemoError(
                f"{source}: video {k}: the bird jumps by up to {jump.max() * HEIGHT:.0f} px between frames "
                f"(the game moves it at most {max(MAX_FALL, -FLAP_SPEED)} px a frame; over "
                f"{2 * max(MAX_FALL, -FLAP_SPEED)} is refused): is it a Flappy Bird video?")
        if missing.any():
            y[missing] = np.interp(np.flatnonzero(missing), np.flatnonzero(~missing), y[~missing])
        moving = (np.diff(y) != 0).mean()  # a bird in flight moves in nearly every frame (95 % here)
        if moving < 0.5:
            raise common.DemoError(
                f"{source}: video {k}: the yellow found moves in {moving:.0%} of the frames "
                "(a flying bird in nearly all): is it a Flappy Bird video?")
        gray.append(np.stack([common.gray_resize(f, OBS_SIZE) for f in video]))
        heights.append(y.astype(np.float32))
    if actions is not None:
        if (actions.ndim != 2
            or len(actions) != len(episodes)
            or any(actions.shape[1] < len(v) - 1 for v in episodes)):
            raise common.DemoError(f"{source}: 'actions' must be (episodes, steps - 1), got {actions.shape}")
        if actions.dtype.kind not in "iub" or not np.isin(actions, (0, 1)).all():
            raise common.DemoError(f"{source}: 'actions' must be 0 (no flap) or 1 (flap)")
        actions = [actions[k, :len(v) - 1].astype(np.int64) for k, v in enumerate(episodes)]
    return gray, heights, actions


def expert_data(args, cache):
    """The demos as gray frames, heights and (if known) actions, cached: {name: list of arrays}."""
    if args.demos:
        key = "file-" + runs.file_hash(args.demos)
    else:
        key = runs.config_hash("demos", args.n_demos, args.episode_len)
    path = runs.cached(cache / f"demos80_{key}.npz", lambda: expert_videos(args, cache, key))
    return read_cached_videos(path), key


def expert_videos(args, cache, key):
    """A --demos file's videos, or the expert's (saved as a user's videos would be), as a cache file."""
    if args.demos:
        videos = common.load_videos(args.demos)
        npz = Path(args.demos).suffix == ".npz"
        actions = common.read_npz(args.demos, ("actions",)).get("actions") if npz else None
        return video_file(*process_videos([redraw(v, args.demos) for v in videos], actions, args.demos))
    frames, lengths, actions, steps = generate_demos(args)
    videos_path = cache / f"expert_videos_{key}.npz"  # the videos, as a user's would be
    common.save_npz(videos_path, frames=frames, lengths=lengths)
    print(f"expert: {len(steps)} videos, steps survived {[s for s, _, _ in steps]}, "
          f"pipes {[p for _, p, _ in steps]}; saved {videos_path}")
    videos = [frames[k, :m] for k, m in enumerate(lengths)]
    return video_file(*process_videos(videos, actions, str(videos_path)))


def video_file(frames, heights, actions=None):
    """process_videos' output as the arrays of one npz: gray frames, heights and (if known) actions, one
    fewer than frames, zero-padded to the longest video, with the lengths."""
    lengths = np.array([len(f) for f in frames])
    n = lengths.max()
    extra = {"actions": common.pad_episodes(actions, n - 1)} if actions is not None else {}
    return dict(frames=common.pad_episodes(frames), heights=common.pad_episodes(heights), lengths=lengths,
                **extra)


def read_cached_videos(path):
    """A cache file of padded videos (expert_data's, train_reference's random flapping) -> {"frames",
    "heights" and, if known, "actions": a list of arrays, one a video}."""
    padded = common.read_npz(path)  # each array decompressed once
    n = padded["lengths"]
    out = {"frames": [padded["frames"][k, :m].copy() for k, m in enumerate(n)],
           "heights": [padded["heights"][k, :m].copy() for k, m in enumerate(n)]}
    if "actions" in padded:
        out["actions"] = [padded["actions"][k, :m - 1].copy() for k, m in enumerate(n)]
    return out


def stack(frames):
    """(T, 80, 80) frames of one episode -> (T, 4, 80, 80) observations, as the env stacks them."""
    idx = np.maximum(np.arange(len(frames))[:, None] + np.arange(-STACK + 1, 1)[None], 0)
    return frames[idx]


# ---------------------------------------------------------------------------
# Internal model theta' (LSTM over the frames -> the bird's next height), and BC
# ---------------------------------------------------------------------------
class FrameEncoder(nn.Module):
    """A small conv net per 80x80 gray frame (uint8 in, features out)."""

    def __init__(self, features=128):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(1, 16, 8, 4), nn.ReLU(), nn.Conv2d(16, 32, 4, 2), nn.ReLU(),
                                 nn.Flatten(), nn.Linear(32 * 8 * 8, features), nn.ReLU())

    def forward(self, frames):  # (N, 80, 80) uint8
        return self.net(frames[:, None].float() / 255.0)


class InternalModel(nn.Module):
    """theta': encodes each of the 4 frames of s_t, runs an LSTM over them and predicts
    the bird's height in the next frame (fraction of the screen height). It reads frames
    only: no action, no simulator state."""

    def __init__(self, mean=0.0, std=1.0):
        super().__init__()
        self.encoder = FrameEncoder()
        self.lstm = nn.LSTM(128, 128, batch_first=True)
        self.head = nn.Linear(128, 1)
        self.register_buffer("mean", torch.tensor(float(mean)))
        self.register_buffer("std", torch.tensor(float(std)))

    def forward(self, obs):  # (N, 4, 80, 80) uint8 -> standardised height (N,)
        n = obs.shape[0]
        z = self.encoder(obs.reshape(n * STACK, OBS_SIZE, OBS_SIZE)).view(n, STACK, -1)
        return self.head(self.lstm(z)[0][:, -1])[:, 0]

    def predict(self, obs):
        with torch.no_grad():
            return (self(torch.as_tensor(obs)) * self.std + self.mean).numpy()


def train_models(args, cache, demos, demo_key, needed):
    """Step 1 of Algorithm 1 for the chosen curves, each model loaded from the cache where it is there:
    theta' on all demo videos but the last, which measures its error. Returns {curve: what its reward
    reads, as runs.Run's fields}; behaviour cloning's is the demos' cache file (each of its runs trains
    its policy: train_bc)."""
    demo_file = cache / f"demos80_{demo_key}.npz"  # BC and the state-only peers read the demos themselves
    inputs = {name: dict(demo_file=demo_file) for name in ("bc", "gaifo", "bco")}
    held_out = 1 if len(demos["frames"]) > 1 else 0
    train = slice(0, len(demos["frames"]) - held_out)
    test = slice(-1, None) if held_out else train
    if {"proposed", "contrast"} & needed:
        key = runs.config_hash("internal_model", demo_key, args.model_epochs)
        theta = runs.cached(cache / f"internal_model_{key}.pt",
                            lambda: train_theta(args, demos["frames"][train], demos["heights"][train]))
        e = bird_errors(load_model(theta), demos["frames"][test], demos["heights"][test])
        print(f"internal model: held-out error median {np.median(e) * HEIGHT:.2f} px, 90 % "
              f"{np.quantile(e, 0.9) * HEIGHT:.2f} px (sigma = {args.sigma * HEIGHT:.1f} px)")
        inputs["proposed"] = dict(model_file=theta)
    if "contrast" in needed:
        inputs["contrast"] = train_reference(args, cache, demos, theta)  # ours: Beyond the paper
    return inputs


def train_theta(args, frames, heights, name="internal model", stats=None):
    """theta' (and the contrast curve's theta_0, given theta's stats): the frames s_t -> the bird's height
    in the next frame, in units of the training heights' mean and std (theta's, for theta_0)."""
    common.seed_everything(0)
    x = np.concatenate([stack(f)[:-1] for f in frames])
    y = np.concatenate([h[1:] for h in heights])
    init = stats or dict(mean=float(y.mean()), std=float(y.std() + 1e-6))
    model = InternalModel(**init)
    y = (y - init["mean"]) / init["std"]
    return common.fit_model(name, model, init, x, y.astype(np.float32), args.model_epochs, batch_size=64)


def load_model(path):
    """theta' (or theta_0) from its file (common.model_file)."""
    return common.load_model(path, InternalModel)


def bird_errors(model, frames, heights):
    """e = |y_{t+1} - theta'(s_t)| along each video, in fractions of the screen height."""
    x = np.concatenate([stack(f)[:-1] for f in frames])
    return np.abs(model.predict(x) - np.concatenate([h[1:] for h in heights]))


def train_bc(demos, args, seed):
    """Behaviour cloning: the Q-network's layers as a flap/no-flap classifier on the demos' (frames, action)
    pairs."""
    if "actions" not in demos:
        raise common.DemoError(
            f"{args.demos}: no 'actions' array; behaviour cloning (bc) needs the expert's actions"
        )
    common.seed_everything(seed)
    x = np.concatenate([stack(f)[:-1] for f in demos["frames"]])
    y = np.concatenate(demos["actions"])
    policy = QNetwork()
    common.fit(policy, x, y, args.bc_epochs, batch_size=64, lr=args.learning_rate, seed=seed, desc="train bc",
               loss_fn=F.cross_entropy)
    return policy


# ---------------------------------------------------------------------------
# Reward functions of the figure; the paper's equation numbers
# ---------------------------------------------------------------------------
class ShapedReward(gym.Wrapper):
    """Replaces the game reward (12), +0.1 alive, +1 through a pipe, -1 on collision, by (13) or the contrast:
    both read the bird's height s'_{t+1} found in the next frame by image processing (never the simulator's).
    """

    def __init__(self, env, name, args, model=None, reference=None, sigma2=1.0):
        super().__init__(env)
        self.name = name
        self.args = args
        self.model = model
        self.reference = reference
        self.sigma2 = sigma2

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.obs = obs
        return obs, info

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        if self.name == "gaifo":  # GAIfO: r = log D - log(1 - D) of the current D, from the frames
            reward = float(self.model.reward(transition(self.obs[None], next_obs[None]))[0])
        elif self.name != "game":
            reward = self.model_reward(self.obs, self.env.render())
        self.obs = next_obs
        return next_obs, reward, terminated, truncated, info

    def model_reward(self, obs, next_frame):
        """(13) r = exp(-||s'_{t+1} - theta'(s_t)||^2 / 2 sigma^2) (--no-squared-error: of the error, as
        printed), or ours, r = k(e) - k(e_0), k(e) = exp(-e^2 / 2 sigma^2), e_0 theta_0's error."""
        y = bird_position(next_frame)
        if np.isnan(y):  # no bird in the frame: no reward
            return 0.0
        e = abs(y - float(self.model.predict(obs[None])[0]))
        if self.name == "contrast":
            e0 = abs(y - float(self.reference.predict(obs[None])[0]))
            return float(common.contrast_reward(e, e0, self.sigma2))
        return float(common.gaussian_reward(e ** 2 if self.args.squared_error else e, self.args.sigma))


def make_env(args, run=None, learnt=None):
    """The game; for a training run, with the run's reward r_t (ShapedReward, its model(s) loaded, or the
    reward `learnt` during the run: GAIfO's D) and the episode returns (RecordEpisodeStatistics)."""
    env = gym.make("InternalModelFlappyBird-v0", max_episode_steps=args.episode_len)
    if run is None:
        return env
    model = learnt
    if model is None and run.model_file:
        model = load_model(run.model_file)
    reference = load_model(run.reference_file) if run.reference_file else None
    if learnt:  # DAC: a crash leads to the absorbing state, which D scores (Beyond the paper)
        env = common.AbsorbingState(env)
    env = ShapedReward(env, run.reward, args, model, reference, **run.constants())
    return gym.wrappers.RecordEpisodeStatistics(env)


# ---------------------------------------------------------------------------
# RL: DQN (Mnih et al. 2015) with a target network and epsilon-greedy exploration
# ---------------------------------------------------------------------------
class QNetwork(nn.Module):
    """Three conv and two FC layers, ReLU (paper; the sizes of Keras-FlappyBird's network).
    Also the behaviour-cloning classifier (its two outputs are then the action logits)."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(STACK, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
                                 nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(64 * 6 * 6, 512),
                                 nn.ReLU(), nn.Linear(512, 2))

    def forward(self, obs):  # uint8 (N, 4, 80, 80): frames stay uint8 until here
        return self.net(obs.float() / 255.0)


class FrameReplay:
    """Replay memory that stores each 80x80 frame once, uint8 (6.4 kB a step, not 4 x 2 x 6.4):
    slot i holds a frame, its step in the episode, and the transition that leaves it.
    A stack is rebuilt from the slots before it, repeating an episode's first frame."""

    def __init__(self, size):
        self.frames = np.zeros((size, OBS_SIZE, OBS_SIZE), np.uint8)
        self.t = np.zeros(size, np.int64)  # step of the frame in its episode
        self.actions = np.zeros(size, np.int64)
        self.rewards = np.zeros(size, np.float32)
        self.dones = np.zeros(size, np.float32)
        self.has_next = np.zeros(size, bool)
        self.size = size
        self.pos = 0
        self.count = 0
        self.writes = 0  # in all: a checkpoint saves the slots written since the one before

    def _write(self, frame, t):
        i = self.pos
        self.writes += 1
        self.frames[i] = frame
        self.t[i] = t
        self.has_next[i] = False
        self.pos = (i + 1) % self.size
        self.count = min(self.count + 1, self.size)
        return i

    def start(self, obs):
        self._write(obs[-1], 0)

    def add(self, action, reward, next_obs, done):
        """The transition from the last frame written to next_obs's newest frame."""
        i = (self.pos - 1) % self.size
        self.actions[i] = action
        self.rewards[i] = reward
        self.dones[i] = done
        self._write(next_obs[-1], self.t[i] + 1)
        self.has_next[i] = True

    def _stack(self, idx):
        back = np.minimum(np.arange(STACK - 1, -1, -1)[None], self.t[idx][:, None])
        stacks = self.frames[(idx[:, None] - back) % self.size]
        stacks[~stacks[:, -1].any((1, 2))] = 0  # DAC's absorbing state (a GAIfO run's): all four frames zero
        return stacks

    def sample(self, n, rng, device):
        oldest = (self.pos - self.count) % self.size  # its predecessors are gone: skip the first STACK slots
        idx = np.empty(0, np.int64)
        while len(idx) < n:
            cand = (oldest + STACK + rng.integers(0, self.count - STACK - 1, 2 * n)) % self.size
            idx = np.concatenate([idx, cand[self.has_next[cand]]])[:n]
        nxt = (idx + 1) % self.size
        return [torch.as_tensor(v, device=device)
                for v in (self._stack(idx), self.actions[idx], self.rewards[idx], self._stack(nxt),
                          self.dones[idx])]


def epsilon(args, step):
    span = args.exploration_fraction * args.total_timesteps
    return args.start_e + min(step / span, 1.0) * (args.end_e - args.start_e)


def q_networks(args, device):
    """The Q-network, its target network (a copy) and the Q-network's Adam: its foreach form, the arithmetic
    of torch's CPU default (one tensor at a time) bit for bit (tested), with less overhead per step; with
    --fast, channels-last weights (oneDNN's convolutions are faster on them) and fused Adam (one pass over
    each tensor a step, other rounding)."""
    q_network = QNetwork().to(device)
    target_network = QNetwork().to(device)
    target_network.load_state_dict(q_network.state_dict())
    if args.job.fast:
        q_network.to(memory_format=torch.channels_last)
        target_network.to(memory_format=torch.channels_last)
    kind = {"fused": True} if args.job.fast else {"foreach": True}
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, **kind)
    return q_network, target_network, optimizer


METRICS = ["step", "score", "pipes", "train_return", "epsilon", "reward_mean", "td_loss", "q_mean", "sps"]


def train_run(args, run, learnt_reward=None):
    """Step 2 of Algorithm 1 for one (reward, seed) run: DQN on the run's reward r_t (make_env), a greedy
    evaluation every eval_every steps. learnt_reward(args, run, device): for a reward that is learnt during
    the run (gaifo_for, Beyond the paper), that reward: the env pays it, each replayed batch is paid anew."""
    device = runs.pick_device(args.job.device)
    common.seed_everything(run.seed)
    rng = np.random.default_rng(run.seed)
    learnt = learnt_reward(args, run, device) if learnt_reward else None
    env = make_env(args, run, learnt)
    env.action_space.seed(run.seed)
    q_network, target_network, optimizer = q_networks(args, device)
    rb = FrameReplay(min(args.buffer_size, args.total_timesteps + 1))
    # run plumbing: metrics.csv and the checkpoints a stopped run resumes from (a learnt reward's with them)
    log = runs.RunLog(run.out, METRICS, ["td_loss", "q_mean"], env, rb,
                      q_network=q_network, target_network=target_network, optimizer=optimizer, rng=rng,
                      learnt=learnt)

    obs, _ = env.reset(seed=run.seed)
    rb.start(obs)
    obs, start = log.resume(obs)  # a stopped run goes on from its last checkpoint (rb has obs)
    for global_step in range(start, args.total_timesteps):
        eps = epsilon(args, global_step)
        if rng.random() < eps:
            action = int(env.action_space.sample())
        else:
            with torch.no_grad():
                action = int(q_network(torch.as_tensor(obs, device=device)[None]).argmax(1)[0])
        next_obs, reward, terminated, truncated, info = env.step(action)
        rb.add(action, reward, next_obs, terminated)  # truncation bootstraps: only terminations are "done"
        log.step(reward, info)
        obs = next_obs
        if terminated or truncated:
            obs, _ = log.env_reset(env)  # env.reset()
            rb.start(obs)

        if global_step >= max(args.learning_starts, 4 * STACK) and global_step % args.train_frequency == 0:
            b_obs, b_act, b_rew, b_next, b_done = rb.sample(args.batch_size, rng, device)
            if learnt:  # the batch paid by the current learnt reward, which then learns from the batch
                b_rew = learnt.relabel(transition(b_obs, b_next), rng=rng)
            with torch.no_grad():
                target = b_rew + args.gamma * (1 - b_done) * target_network(b_next).max(1).values
            q = q_network(b_obs).gather(1, b_act[:, None])[:, 0]
            loss = F.mse_loss(q, target)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            log.update(loss, q.mean())
        if global_step % args.target_update == 0:
            target_network.load_state_dict(q_network.state_dict())

        if (global_step + 1) % args.eval_every == 0 or global_step + 1 == args.total_timesteps:
            score, pipes = evaluate(q_network, args, device)
            log.log(global_step + 1, score=score, pipes=pipes, epsilon=eps)
        log.save_if_due(global_step + 1)  # run plumbing: a checkpoint at the first episode start after a row
    if args.job.gif:
        save_gif(q_network, args, device, Path(run.out) / "policy.gif")
    log.finish()


EVAL_SEED = 10_000  # evaluation episodes use seeds 10000, 10001, ...: never a training seed


def evaluate(policy, args, device, episodes=None):
    """Greedy policy on fixed-seed episodes, all stepped together: mean steps survived
    (episode_len at most) and mean pipes passed. `policy` maps observations to action scores."""
    envs = [FlappyBirdEnv() for _ in range(episodes or args.eval_episodes)]
    obs = np.stack([env.reset(seed=EVAL_SEED + i)[0] for i, env in enumerate(envs)])
    steps = np.full(len(envs), args.episode_len)
    active = np.ones(len(envs), bool)
    for t in range(args.episode_len):
        with torch.no_grad():
            actions = policy(torch.as_tensor(obs[active], device=device)).argmax(1).cpu().numpy()
        for i, a in zip(np.flatnonzero(active), actions):
            obs[i], _, crashed, _, _ = envs[i].step(a)
            if crashed:
                active[i] = False
                steps[i] = t + 1
        if not active.any():
            break
    return float(steps.mean()), float(np.mean([env.pipes_passed for env in envs]))


# ---------------------------------------------------------------------------
# The figure, and main
# ---------------------------------------------------------------------------
def reference_levels(args):
    """Scores of the expert and of never / always flapping, on the evaluation seeds."""
    levels = {}
    for label, act in (("expert", LookAheadExpert()), ("never flap", lambda env: 0)):
        steps = []
        for i in range(args.eval_episodes):
            env = FlappyBirdEnv()
            env.reset(seed=EVAL_SEED + i)
            for t in range(args.episode_len):
                if env.step(act(env))[2]:
                    break
            steps.append(t + 1)
        levels[label] = float(np.mean(steps))
    return levels


def train_curve(args, run):
    """One (reward, seed) run of the figure: behaviour cloning and BCO learn without RL; every other curve
    is train_run's DQN, GAIfO's with its discriminator learnt alongside (both peers: Beyond the paper)."""
    if run.reward == "bc":  # behaviour cloning needs no RL: its greedy policy is evaluated once
        device = runs.pick_device(args.job.device)
        policy = train_bc(read_cached_videos(run.demo_file), args, run.seed).to(device)
        score, pipes = evaluate(policy, args, device)
        return runs.log_once(run.out, METRICS, step=0, score=score, pipes=pipes, epsilon=0.0)
    if run.reward == "bco":
        return train_bco(args, run)
    return train_run(args, run, gaifo_for if run.reward == "gaifo" else None)


def main(args):
    exp_dir = runs.experiment_dir(args, "flappy.py")  # this script's (script.txt): another's is refused
    run_inputs = {}  # curve -> the files and constants its runs read (runs.Run's fields); --plot-only: none
    if not args.job.plot_only:
        torch.set_num_threads(runs.cpus())
        cache = Path(args.job.run_dir) / "cache" / "flappy"
        demos, demo_key = expert_data(args, cache)
        if "bc" in args.rewards and "actions" not in demos:
            raise common.DemoError(
                f"{args.demos}: no 'actions' array; behaviour cloning (bc) needs the expert's "
                "actions (leave it out with --rewards game proposed contrast)"
            )
        run_inputs = train_models(args, cache, demos, demo_key, set(args.rewards))
        analyse_rewards(args, demos, {k: v for k, v in run_inputs.items() if k in args.rewards}, exp_dir)
        if args.demos:  # videos drawn elsewhere: does their reward hold in this game?
            renderer_gap(args, demos, {k: v for k, v in run_inputs.items() if k in args.rewards}, exp_dir)
        if args.job.plot_reward:
            reward_series(args, {k: v for k, v in run_inputs.items() if k in args.rewards}, exp_dir)
            print(f"wrote {exp_dir / 'reward_series.png'}")
            return
    planned = [] if args.job.plot_only else runs.plan_runs(exp_dir, args, run_inputs)
    if not runs.launch(args, planned, train_curve, args.exp_name):
        return  # submitted to SLURM: --plot-only draws the figure once the jobs have finished
    finished = plots.gather_runs(exp_dir, args.rewards, lambda curve: runs.settings(args, curve))
    if not finished:
        raise SystemExit(f"error: no finished runs under {exp_dir}")
    levels = reference_levels(args)
    text = plots.plot_and_summarise(
        exp_dir, finished, LABELS, levels, f"steps survived (of {args.episode_len})",
        "Flappy Bird: performance of DQN with each reward", lower_is_better=False,
        bounds=(0.0, args.episode_len), compare=("game", STATE_ONLY, levels["never flap"]),
        note=f"Score: mean steps survived in {args.eval_episodes} greedy evaluation episodes (at most "
             f"{args.episode_len} steps), after {args.total_timesteps} training steps; metrics.csv also "
             "holds the pipes passed.")
    # how fast each curve converges: the first evaluation surviving half the episode
    half = args.episode_len / 2

    def first(scores, steps):
        return str(int(steps[np.argmax(scores >= half)])) if (scores >= half).any() else "never"

    speed = [
        f"| {LABELS[name]} | {first(scores.mean(0), steps)} | {', '.join(first(s, steps) for s in scores)} |"
        for name, (steps, scores) in finished.items()
        if len(steps) > 1
    ]
    text += (f"\nFirst evaluation step at which the greedy policy survives {half:.0f} steps or more:\n\n"
             "| curve | the mean curve | each seed |\n|---|---|---|\n" + "\n".join(speed) + "\n")
    common.atomic_write(exp_dir / "summary.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    print(f"wrote {exp_dir / 'figure.png'} and {exp_dir / 'summary.md'}")


# ---------------------------------------------------------------------------
# Beyond the paper: videos drawn by another renderer, redrawn as this game draws them; the contrast curve's
# theta_0 (ours), the reward analysis and series, the state-only peers GAIfO and BCO (Torabi, Warnell,
# Stone 2018), the policy's GIF
# ---------------------------------------------------------------------------
def pipe_speed(video):
    """How far the pipes move to the left between frames, in the game's pixels (its screen's width; negative:
    to the right, as in a mirrored video), from the columns that an upper pipe's green covers in the top
    eighth (above every gap); None where none is seen, or in a video of under 60 frames (too few for redraw()
    to tell the pipes from their background)."""
    if len(video) < 60:
        return None
    top = video[:, :len(video[0]) // 8].astype(np.int16)
    cols = (np.abs(top - PIPE_RGB).sum(-1) < 60).any(1)  # (T, width): the columns a pipe covers
    w = cols.shape[1]
    if not cols[:-1].any():
        return None
    scale = WIDTH / w
    most = int(4 * PIPE_SPEED / scale)
    shifts = sorted(range(-most, most + 1), key=lambda s: (abs(s), -s))  # a tie: the smallest, leftwards
    mismatch = [(cols[1:, :w - s] ^ cols[:-1, s:]).sum() if s >= 0 else
                (cols[1:, -s:] ^ cols[:-1, :w + s]).sum() for s in shifts]
    return shifts[int(np.argmin(mismatch))] * scale


def median_over_frames(frames):
    """Each pixel's median over the frames (axis 0), its NaNs left out; NaN where all are: np.nanmedian's
    values, ten times quicker here (numpy's goes through masked arrays). Sorted, NaNs come last; the median
    is the mean of the middle two of the n numbers (the middle one twice where n is odd)."""
    ordered = np.sort(frames, axis=0)
    n = (~np.isnan(frames)).sum(0)[None]
    middle = [np.take_along_axis(ordered, k, 0)[0] for k in (np.maximum(n - 1, 0) // 2, n // 2)]
    return (middle[0] + middle[1]) / 2


def redraw(video, source="demos"):
    """A video drawn elsewhere -> as this game draws its videos (256 x 144, black sky): the play area (the
    frame's top to its ground line) scaled to this game's; the background (each pixel's median over the
    video) removed; what moves in the play area drawn as this game's pipes, and the bird (the yellow in its
    column band) as this game's 34 x 24 box around its centre. theta' then learns, and its reward compares,
    heights in this game's units whatever the renderer's sprite, anchor, sky or frame size (docs/flappy.md,
    "Your own videos"). The ground line is where the lowest pipes end (ground_row)."""
    T, _, w, _ = video.shape
    sample = video[::max(1, T // 60)].astype(np.float32)
    sample[_yellow(sample)] = np.nan  # the bird: where it stays for a while, still not the background
    background = np.nan_to_num(median_over_frames(sample)).astype(np.int16)  # all NaN (always yellow): 0
    # 100 frames at a time: a long video at full size does not fit in memory as int16
    masks = [_moving_and_yellow(video[k:k + 100], background) for k in range(0, T, 100)]
    pipes = np.concatenate([m[0] for m in masks])
    yellow = np.concatenate([m[1] for m in masks])
    ground = ground_row(pipes)
    if ground is None:
        raise common.DemoError(
            f"{source}: no pipes found moving across the frames: is it a Flappy Bird video?")
    play = int(GROUND_Y) // VIDEO_SCALE  # this game's ground line, in its videos' rows
    src_rows = ((np.arange(play) + 0.5) * ground / play).astype(int)
    src_cols = ((np.arange(WIDTH // VIDEO_SCALE) + 0.5) * w / (WIDTH // VIDEO_SCALE)).astype(int)
    out = np.zeros((T, HEIGHT // VIDEO_SCALE, WIDTH // VIDEO_SCALE, 3), np.uint8)
    out[:, play:] = GROUND_RGB
    # the bird's box in this game's video pixels: a pixel it covers in part is that share as bright
    bird_h = BIRD_H / VIDEO_SCALE
    bird_cols, col_cover = _cover(BIRD_X / VIDEO_SCALE, BIRD_W / VIDEO_SCALE)
    out[:, :play][pipes[:, src_rows][:, :, src_cols]] = PIPE_RGB
    for t, bird in enumerate(yellow[:, :ground].any(2)):
        seen = np.flatnonzero(bird)
        if len(seen):  # its centre row, in this game's video rows; no bird seen: none drawn
            rows, row_cover = _cover((seen.mean() + 0.5) * play / ground - bird_h / 2, bird_h)
            keep = (rows >= 0) & (rows < play)
            # the sprite's blended edges move too: cleared, 2 px around the box
            out[t, max(rows[0] - 2, 0):max(rows[-1] + 3, 0), bird_cols[0] - 2:bird_cols[-1] + 3] = 0
            box = np.outer(row_cover[keep], col_cover)[..., None] * np.array(BIRD_RGB)
            out[t, rows[keep, None], bird_cols[None]] = box.round().astype(np.uint8)
    return out


def ground_row(pipes):
    """The row below the lowest one that pipes cross (None where none do), from what moves (T, h, w): a row
    where something moves in part of the width; of those, where some move in runs of about a pipe's width,
    the lowest of these. A scrolling ground moves across the whole width, or (a real renderer's grass
    stripes) in half of it, in short runs; a short video's pipes, in the background's median, only at
    their edges."""
    share = pipes.mean((0, 2))  # per row: how much of the width moves
    rows = np.flatnonzero((share > 0.02) & (share < 0.6))
    starts = (pipes[:, :, 1:] & ~pipes[:, :, :-1]).sum((0, 2)) + pipes[:, :, 0].sum(0)
    run = pipes.sum((0, 2)) / np.maximum(starts, 1)  # per row: the mean length of a moving run, px
    wide = rows[run[rows] > 0.5 * PIPE_W * pipes.shape[2] / WIDTH]
    return (wide if len(wide) else rows).max() + 1 if len(rows) else None


def _cover(start, length):
    """The pixels that [start, start + length) overlaps, and the share of each it covers."""
    pixels = np.arange(int(np.floor(start)), int(np.ceil(start + length)))
    return pixels, np.clip(np.minimum(pixels + 1, start + length) - np.maximum(pixels, start), 0, 1)


def _moving_and_yellow(frames, background):
    """(what moves but is not the bird, the bird's yellow): masks of frames (T, h, w, 3), given the
    background."""
    pixels = frames.astype(np.int16)
    moving = sum(np.abs(pixels[..., c] - background[..., c]) for c in range(3)) > 60
    yellow = _yellow(pixels)
    return moving & ~yellow, yellow


def _yellow(frames):
    """The bird's yellow in the column band where it flies (as bird_rows sees it): (T, h, w) of frames."""
    yellow = np.zeros(frames.shape[:3], bool)
    band = slice(int(frames.shape[2] * 0.15), int(frames.shape[2] * 0.36))
    yellow[:, :, band] = is_yellow(frames[:, :, band])
    return yellow


def train_reference(args, cache, demos, theta_path):
    """theta_0 of the contrast curve: theta's network, input (4 frames), target (the bird's next
    height found by image processing), statistics and training, on videos of uniformly random
    flapping, as many transitions as theta had. sigma^2 from theta's errors on the held-out video
    (common.contrast_sigma2)."""
    theta = load_model(theta_path)
    n_transitions = sum(len(f) - 1 for f in demos["frames"][:-1])
    key = runs.config_hash("contrast_theta0", args.model_epochs, n_transitions, args.episode_len)
    path = runs.cached(cache / f"contrast_theta0_{key}.pt",
                       lambda: train_theta0(args, cache, n_transitions, theta))
    sigma2 = common.contrast_sigma2(bird_errors(theta, demos["frames"][-1:], demos["heights"][-1:]))
    print(f"contrast: sigma = {np.sqrt(sigma2) * HEIGHT:.2f} px (root median squared error of theta, "
          "held-out video)")
    return dict(model_file=theta_path, reference_file=path, sigma2=sigma2)


def train_theta0(args, cache, n_transitions, theta):
    """theta_0 on videos of random flapping (random_play_file), with theta's statistics."""
    random_key = runs.config_hash("random", n_transitions, args.episode_len)
    path = runs.cached(cache / f"random80_{random_key}.npz", lambda: random_play_file(args, n_transitions))
    flapping = read_cached_videos(path)
    stats = dict(mean=float(theta.mean), std=float(theta.std))
    return train_theta(args, flapping["frames"], flapping["heights"], "contrast theta_0", stats)


def random_play_file(args, n_transitions):
    """Gray frames and the heights found in them, of uniformly random flapping: cached like the demos."""
    videos = random_play(args, n_transitions, seed=54321, flap_probability=0.5)
    return video_file(*process_videos(videos, source="random flapping"))


def analyse_rewards(args, demos, run_inputs, exp_dir, seed=30_000):
    """What each internal-model reward of this command pays: on the held-out expert video, on
    fresh videos of uniformly random flapping and of never flapping (as many transitions).
    Writes reward_analysis.md; returns its rows' numbers."""
    n = len(demos["frames"][-1]) - 1
    sets = [(demos["frames"][-1:], demos["heights"][-1:])]
    for k, p in enumerate((0.5, 0.0)):
        frames, heights, _ = process_videos(random_play(args, n, seed + 1000 * k, p), source="analysis")
        sets.append((frames, heights))
    rewards = {}
    if "proposed" in run_inputs:
        e = [bird_errors(load_model(run_inputs["proposed"]["model_file"]), *s) for s in sets]
        trained = ", as trained" if args.squared_error else ""
        rewards[f"proposed (13) exp(-e^2 / 2 sigma^2), sigma = {args.sigma}{trained}"] = [
            common.gaussian_reward(v ** 2, args.sigma) for v in e]
        trained = "" if args.squared_error else ", as trained"
        rewards[f"proposed (13) as printed, exp(-e / 2 sigma^2){trained}"] = [
            common.gaussian_reward(v, args.sigma) for v in e]
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        e = [bird_errors(load_model(contrast["model_file"]), *s) for s in sets]
        e0 = [bird_errors(load_model(contrast["reference_file"]), *s) for s in sets]
        rewards.update(common.contrast_analysis_rows(e, e0, contrast["sigma2"]))
    if not rewards:
        return {}
    setting = (f"The held-out expert video ({n} transitions), and as many transitions of fresh videos of "
               "uniformly random flapping and of never flapping; reward per transition, errors on the bird's "
               "height found in the frames.")
    return common.write_reward_analysis(exp_dir, "Flappy Bird", setting, rewards, nothing="never flap")


GAP_SHARE = 0.25  # a reward paying this game's expert under this share of what it pays the videos: flagged
GAP_AUC = 0.75  # and one that ranks this game's expert above its random flapping less often than this


def renderer_gap(args, demos, run_inputs, exp_dir, seed=60_000):
    """With --demos (videos drawn elsewhere), before any RL: what each internal-model reward pays in the
    game the agent trains in, along this game's expert, random flapping and never flapping, beside the
    held-out video given; flagged, with a warning, where it pays this game's expert under GAP_SHARE of what
    it pays that video or ranks it above random flapping with an AUC under GAP_AUC: a reward that pays the
    videos well can be nearly zero in the game itself. Writes renderer_gap.md; returns {label: flagged}."""
    n = len(demos["frames"][-1]) - 1
    expert_frames, lengths, _, _ = generate_demos(replace(args, n_demos=1, episode_len=n), seed=seed)
    sets = {"the held-out video given": (demos["frames"][-1:], demos["heights"][-1:]),
            "this game's expert": process_videos([expert_frames[0, :lengths[0]]], source="this game")[:2]}
    for name, p in (("random flapping", 0.5), ("never flapping", 0.0)):
        sets[name] = process_videos(random_play(args, n, seed + 1 + int(p * 10), p), source="this game")[:2]
    rewards = {}
    if "proposed" in run_inputs:
        model = load_model(run_inputs["proposed"]["model_file"])
        rewards["proposed (13), as trained"] = [
            common.gaussian_reward(e ** 2 if args.squared_error else e, args.sigma)
            for e in (bird_errors(model, *v) for v in sets.values())]
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        theta = load_model(contrast["model_file"])
        theta0 = load_model(contrast["reference_file"])
        rewards["contrast, as trained"] = [
            common.contrast_reward(bird_errors(theta, *v), bird_errors(theta0, *v), contrast["sigma2"])
            for v in sets.values()]
    header = " | ".join(f"{name}, mean" for name in sets)
    rows = [f"| reward | {header} | this game's expert > random (AUC) | this game's expert, share of the "
            "video's | flagged |", "|---" * (len(sets) + 4) + "|"]
    flagged = {}
    for label, (video, expert, random_flaps, never) in rewards.items():
        share = float(np.mean(expert) / np.mean(video)) if np.mean(video) > 0 else float("nan")
        ranking = common.auc(expert, random_flaps)
        flagged[label] = not (share >= GAP_SHARE and ranking >= GAP_AUC)
        means = " | ".join(f"{np.mean(v):.4g}" for v in (video, expert, random_flaps, never))
        mark = "**yes**" if flagged[label] else "no"
        rows.append(f"| {label} | {means} | {ranking:.3f} | {share:.3f} | {mark} |")
    text = (f"# Flappy Bird: your videos' reward in the game the agent trains in\n\n{args.demos}: the "
            f"held-out video ({n} transitions) beside as many of this game's expert, random flapping and "
            "never flapping; reward per transition, before any RL.\n\n" + "\n".join(rows) + "\n")
    for label, bad in flagged.items():
        if bad:
            text += (f"\nWARNING: {label}: in this game it pays the expert little of what it pays your "
                     "videos, or ranks nothing: your videos' bird moves otherwise than this game's even once "
                     "redrawn (frames upside down, another frame rate, the play area not found: "
                     "docs/flappy.md, \"Your own videos\"), and RL on this reward is unlikely to learn.\n")
    common.atomic_write(Path(exp_dir) / "renderer_gap.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    return flagged


def reward_series(args, run_inputs, exp_dir, seed=50_000, steps=300):
    """What each internal-model reward pays for flapping and for not flapping, step by step along a
    fresh expert episode (seed never in the demos), the expert's choice marked: reward_series.png.
    Returns {label: (reward of flap (steps,), of no flap (steps,), the expert's actions (steps,))}."""
    import matplotlib.pyplot as plt

    curves = {}
    if "proposed" in run_inputs:
        model = load_model(run_inputs["proposed"]["model_file"])
        curves[f"{LABELS['proposed']}, as trained"] = ShapedReward(FlappyBirdEnv(), "proposed", args, model)
        if args.squared_error:
            printed = replace(args, squared_error=False)
            curves[f"{LABELS['proposed']}, as printed (of e, not e^2)"] = ShapedReward(
                FlappyBirdEnv(), "proposed", printed, model)
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        theta, theta0 = (load_model(contrast[k]) for k in ("model_file", "reference_file"))
        curves["contrast, as trained: k(e) - k(e_0)"] = ShapedReward(
            FlappyBirdEnv(), "contrast", args, theta, theta0, sigma2=contrast["sigma2"])
    env = FlappyBirdEnv()
    expert = LookAheadExpert()
    obs, _ = env.reset(seed=seed)
    series = {label: np.zeros((2, steps)) for label in curves}
    actions = np.zeros(steps, int)
    for t in range(steps):
        actions[t] = expert(env)
        for a in (0, 1):  # the next frame of each action, from a copy of the game
            other = copy.deepcopy(env)
            other.step(a)
            for label, shaped in curves.items():
                series[label][a, t] = shaped.model_reward(obs, other.render())
        obs, _, crashed, _, _ = env.step(actions[t])
        if crashed:  # the expert looks ahead: it does not, in practice
            steps = t + 1
            break
    actions = actions[:steps]
    series = {label: rewards[:, :steps] for label, rewards in series.items()}
    fig, axes = plt.subplots(len(curves), 1, figsize=(11.5, 2.4 * len(curves)), squeeze=False, sharex=True)
    for ax, (label, (no_flap, flap)) in zip(axes[:, 0], series.items()):
        ax.plot(flap, color="tab:orange", lw=1, label="flap")
        ax.plot(no_flap, color="tab:blue", lw=1, label="no flap")
        chosen = np.where(actions == 1, flap, no_flap)
        better = (chosen >= np.where(actions == 1, no_flap, flap)).mean()
        ax.plot(np.arange(steps), chosen, "k.", ms=2, label="the expert's choice")
        ax.set_title(f"{label}: the expert's choice earns at least the other's in {better:.0%} of the steps",
                     fontsize=9)
        ax.set_ylabel("reward a step", fontsize=8)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False)  # off the data
    axes[-1, 0].set_xlabel(f"step of a fresh expert episode (seed {seed})")
    fig.tight_layout()
    path = Path(exp_dir) / "reward_series.png"
    common.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80, format="png"))
    plt.close(fig)
    return {label: (flap, no_flap, actions) for label, (no_flap, flap) in series.items()}


def transition(obs, next_obs):
    """(N, 5, 80, 80) uint8: the 4 frames of s_t and the newest frame of s_{t+1}, what D and M read."""
    return torch.cat([torch.as_tensor(obs), torch.as_tensor(next_obs)[:, -1:]], 1)


class TransitionNet(nn.Module):
    """The FrameEncoder's conv layers over a transition's 5 frames as channels, then 128 ReLU units:
    GAIfO's D (one output, the logit of "an expert transition") or BCO's inverse model M (two, the
    logits of no flap and flap)."""

    def __init__(self, outputs):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(STACK + 1, 16, 8, 4), nn.ReLU(), nn.Conv2d(16, 32, 4, 2),
                                 nn.ReLU(), nn.Flatten(), nn.Linear(32 * 8 * 8, 128), nn.ReLU(),
                                 nn.Linear(128, outputs))

    def forward(self, frames):  # (N, 5, 80, 80), uint8 or (the gradient penalty's mixes) float
        out = self.net(frames.float() / 255.0)
        return out[:, 0] if out.shape[1] == 1 else out


class Discriminator(TransitionNet):
    """GAIfO's D(s_t, s_{t+1}): the logit of "an expert transition"."""

    def __init__(self):
        super().__init__(1)


class InverseModel(TransitionNet):
    """BCO's M(s_t, s_{t+1}) -> the logits of no flap and flap."""

    def __init__(self):
        super().__init__(2)


def expert_transitions(demos):
    """Every transition of the demo videos, as D and M read them (transition)."""
    return torch.cat([transition(stack(f)[:-1], stack(f)[1:]) for f in demos["frames"]])


def gaifo_for(args, run, device):
    """GAIfO's reward for train_run (common.GAIfO): this D and the transitions of the run's demo videos, those
    into the absorbing state (common.with_absorbing) after each video that ends in a crash."""
    videos = read_cached_videos(run.demo_file)
    ends = [stack(f)[-1] for f in videos["frames"] if len(f) - 1 < args.episode_len]
    expert = common.with_absorbing((expert_transitions(videos),), torch.as_tensor(np.array(ends)).view(
        -1, STACK, OBS_SIZE, OBS_SIZE), lambda s, s_next: (transition(s, s_next),))
    return common.GAIfO(Discriminator().to(device), tuple(v.to(device) for v in expert), args.gaifo_gp)


BCO_MEMORY = 20_000  # BCO keeps the agent's last 20 000 transitions (uint8: 32 kB each) for M


def train_bco(args, run):
    """BCO(alpha): eval_every steps of uniformly random flapping, then at each evaluation M is fitted on the
    agent's own recent transitions, labels the expert's transitions with its likelier action, and the
    policy (the BC classifier) is cloned from them and evaluated; the next eval_every steps are its own
    play, its action drawn from its softmax. The networks go on from their last fit: bc_epochs epochs the
    first time, 2 after. total_timesteps counts the steps played."""
    device = runs.pick_device(args.job.device)
    common.seed_everything(run.seed)
    rng = np.random.default_rng(run.seed)
    expert = expert_transitions(read_cached_videos(run.demo_file))
    inverse = InverseModel()
    policy = QNetwork()
    env = make_env(args)
    obs, _ = env.reset(seed=run.seed)
    own = deque(maxlen=BCO_MEMORY)  # (transition, action)
    log = runs.MetricsLog(run.out, METRICS)
    for step in range(args.total_timesteps):
        if step < args.eval_every:  # before the first fit: uniformly random flapping
            action = int(rng.integers(2))
        else:
            with torch.no_grad():
                p_flap = float(F.softmax(policy(torch.as_tensor(obs)[None]), 1)[0, 1])
            action = int(rng.random() < p_flap)
        next_obs, _, terminated, truncated, _ = env.step(action)
        own.append((transition(obs[None], next_obs[None])[0], action))
        obs = env.reset()[0] if terminated or truncated else next_obs
        if (step + 1) % args.eval_every == 0 or step + 1 == args.total_timesteps:
            epochs = args.bc_epochs if step < args.eval_every else 2
            x = torch.stack([t for t, _ in own])
            y = torch.as_tensor([a for _, a in own])
            common.fit(inverse, x, y, epochs, batch_size=64, lr=args.learning_rate, seed=step,
                       desc="BCO inverse model", loss_fn=F.cross_entropy)
            with torch.no_grad():
                batches = range(0, len(expert), 512)
                labels = torch.cat([inverse(expert[i:i + 512]).argmax(1) for i in batches])
            common.fit(policy, expert[:, :STACK], labels, epochs, batch_size=64, lr=args.learning_rate,
                       seed=step, desc="BCO policy", loss_fn=F.cross_entropy)
            score, pipes = evaluate(policy.to(device), args, device)
            policy.cpu()
            log.log(step=step + 1, score=score, pipes=pipes)
            runs.report_progress((step + 1) % args.eval_every or args.eval_every)
    if args.job.gif:
        save_gif(policy, args, "cpu", Path(run.out) / "policy.gif")
    log.finish()


def save_gif(policy, args, device, path):
    """The greedy policy on the first evaluation episode, until it crashes: every other frame, half size,
    in real time (15 frames/s)."""
    env = FlappyBirdEnv()
    obs, _ = env.reset(seed=EVAL_SEED)
    frames = [env.render()[::2, ::2]]
    for t in range(args.episode_len):
        with torch.no_grad():
            action = int(policy(torch.as_tensor(obs, device=device)[None]).argmax(1)[0])
        obs, _, crashed, _, _ = env.step(action)
        if t % 2 == 1 or crashed:
            frames.append(env.render()[::2, ::2])
        if crashed:
            break
    common.save_gif(path, frames, env.metadata["render_fps"] / 2)


if __name__ == "__main__":
    args = runs.cli(Args, PRESETS, __doc__)
    with runs.one_line_errors(args):  # a bad file, a full disk or Ctrl-C: one line, not a traceback
        main(args)
