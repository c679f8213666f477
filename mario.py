"""Super Mario Bros. 1-1 from gameplay videos: a 3D-CNN internal model of the next frame as the reward.

Kimura, Chaudhury, Tachibana, Dasgupta (2018), "Internal Model from Observations for Reward
Shaping", Section "Super Mario Bros.". `python mario.py` records 15 expert videos of 1-1 (five
search-based "players"), trains the internal model on the videos only, calibrates zeta from
standing still, analyses the reward (reward_analysis.md), then trains A3C with each reward
(Δposition, Δscore, curiosity, proposed; our contrast; GAIfO's learned one), clones BCO's policy, and
draws the paper's Mario figure with them. The real NES game
comes from gym-super-mario-bros (Python 3.13 or newer). docs/mario.md explains the choices.

How this file runs (its sections are in this order): 1. `main` -> `prepare_reward`: the
expert videos, frames only (`expert_data`); Algorithm 1, step 1, theta' (`train_internal_model`)
and zeta from standing still; 2. `runs.launch` -> `train_curve` for each (curve, seed)
-> `train_run`: step 2, Hogwild A3C, its workers paid by `rollout_rewards` (equations
(15)-(17)); 3. the figure. "Beyond the paper", after `main`: the contrast's theta_0, the
reward analysis, GAIfO, BCO and the GIF.
"""

import json
import os
import sys
import time
import traceback
from collections import Counter, deque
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


Curve = Literal["position", "score", "curiosity", "proposed", "contrast", "gaifo", "bco"]
CURVES = get_args(Curve)
STATE_ONLY = ("proposed", "contrast", "gaifo", "bco")  # the methods that learn from expert frames alone


# ---------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------
@dataclass
class Args:
    preset: runs.Preset = "default"
    """starting settings, which any other flag overrides: smoke (seconds: the tests' run), lab (minutes:
    README, "Presets"), default (the figure), paper (the paper's settings where this script deviates)"""
    exp_name: str = "mario"
    """experiment name: outputs go to <run-dir>/<exp-name>/"""
    rewards: tuple[Curve | Literal["all"], ...] = ("all",)
    """curves to train, or all"""
    seeds: tuple[int, ...] = (1, 2)
    """seeds; each (reward, seed) is one A3C run"""
    total_timesteps: int = 40_000
    """agent steps per A3C run, all workers together (paper: millions; see docs/mario.md)"""
    demos: str = ""
    """gameplay videos of 1-1 instead of the generated ones: .npz, .gif or .mp4 (benchmarks/README.md)"""
    # environment
    episode_len: int = 2000
    """agent steps per episode at most (the game's own timer ends 1-1 after about 1600)"""
    action_repeat: int = 6
    """emulator frames per agent step (paper: 6)"""
    # expert videos
    n_videos: int = 15
    """videos made by the five search-based players, three each (paper: 15 videos of five humans)"""
    search_budget: int = 6000
    """agent steps a player may spend searching (with save states) for one video"""
    demo_skip: int = 1
    """video frames between consecutive demonstration states: 1 for the generated videos (docs/mario.md)"""
    # internal model
    model_filters: int = 32
    """filters of each 3-D conv layer (paper: 32)"""
    model_epochs: int = 10
    """training epochs of the internal model"""
    random_episodes: int = 5
    """random-play episodes that the reward analysis compares held-out expert play with"""
    # A3C (constants of the curiosity paper's implementation, noreward-rl)
    rollout_len: int = 20
    """agent steps per A3C update (noreward-rl: 20)"""
    learning_rate: float = 1e-4
    """shared Adam's learning rate (noreward-rl: 1e-4)"""
    gamma: float = 0.99
    """discount factor (noreward-rl: 0.99)"""
    entropy_coef: float = 0.01
    """entropy bonus weight (noreward-rl: 0.01)"""
    # curiosity (ICM)
    icm_eta: float = 0.01
    """curiosity reward scale: r = eta * 0.5 ||phi_hat - phi||^2 (noreward-rl PREDICTION_BETA: 0.01)"""
    icm_beta: float = 0.2
    """forward-loss weight against the inverse loss (Pathak et al.: 0.2)"""
    icm_loss_scale: float = 10.0
    """ICM loss weight against the policy loss (noreward-rl PREDICTION_LR_SCALE: 10)"""
    gaifo_gp: float = 1.0
    """weight of the gradient penalty on GAIfO's discriminator (DAC: 10; here the largest that leaves D
    separating, benchmarks/gaifo_penalty.py)"""
    curve_options: ClassVar = {"gaifo": ("gaifo_gp",)}  # in GAIfO's config.json alone (runs.settings)
    # evaluation
    eval_every: int = 4_000
    """agent steps between greedy evaluations of the shared model (a separate process)"""
    eval_patience: int = 200
    """a greedy evaluation episode ends after this many steps without a new furthest x"""
    job: Annotated[runs.RunOptions, runs.RUN_FLAGS] = field(default_factory=runs.RunOptions)
    """how the runs are run (runs.RunOptions): the same flags in every script"""
    not_in_config: ClassVar = ("random_episodes",)  # theta_0's data: not in a run's config.json
    job_in_config: ClassVar = ("workers",)  # in it: A3C's worker processes change a run's result

    def __post_init__(self):
        if self.job.launcher == "slurm" and self.job.slurm.cpus:  # a job's CPUs are its run's A3C workers
            self.job.workers = self.job.slurm.cpus
        runs.check_run_options(self, CURVES)
        at_least_1 = ("episode_len", "action_repeat", "n_videos", "search_budget", "demo_skip",
                      "model_filters", "model_epochs", "random_episodes", "rollout_len", "eval_patience")
        runs.check_ranges(self, at_least_1, positive=("learning_rate",),
                          at_least_0=("entropy_coef", "icm_eta", "icm_loss_scale", "gaifo_gp"))
        if not 0 <= self.icm_beta <= 1:
            raise ValueError("--icm-beta must be in [0, 1]")


LABELS = {"position": "Δposition (dense)", "score": "Δscore (sparse)", "curiosity": "curiosity (ICM)",
          "proposed": "proposed (videos only)", "contrast": "contrast: theta vs random-play theta_0",
          "gaifo": "GAIfO, state-only peer", "bco": "BCO, state-only peer"}
# --preset: named starting points (README, "Presets"); a flag given on the command line overrides them.
PRESETS = {
    "smoke": dict(rollout_len=10, episode_len=60, n_videos=2, search_budget=100, model_filters=4,
                  model_epochs=1, random_episodes=1, seeds=(1,), total_timesteps=20, eval_every=20,
                  eval_patience=30),
    # 4 videos (3 to train on), 16 filters, 3 epochs: the analysis and a start of A3C within 5 minutes
    "lab": dict(rewards=("position", "proposed", "contrast"), seeds=(1,), n_videos=4, model_filters=16,
                model_epochs=3, random_episodes=2, total_timesteps=1000, eval_every=500),
    "default": {},
    # the paper's budget: for a bigger machine, with --workers 16 (docs/mario.md, "Speed, budget")
    "paper": dict(total_timesteps=3_000_000, eval_every=100_000),
}


# ---------------------------------------------------------------------------
# Environment: the real NES game (gym-super-mario-bros), the paper's wrappers
# ---------------------------------------------------------------------------
ACTIONS = [["NOOP"], ["up"], ["down"], ["left"], ["left", "A"], ["left", "B"], ["left", "A", "B"], ["right"],
           ["right", "A"], ["right", "B"], ["right", "A", "B"], ["A"], ["B"], ["A", "B"]]  # the paper's 14
NOOP = 0
RIGHT = 7
RIGHT_A = 8
RIGHT_B = 9
RIGHT_A_B = 10
LEFT = 3
OBS_SIZE = 42
STACK = 4
START_X = 40  # info["x_pos"] at the start of 1-1: where standing still stays


def require_mario():
    """gym-super-mario-bros >= 9 (Gymnasium API, ROM inside the wheel) needs Python >= 3.13."""
    if sys.version_info < (3, 13):
        raise SystemExit(f"error: mario.py needs Python 3.13 or newer for gym-super-mario-bros >= 9 (this is "
                         f"{sys.version.split()[0]}); see docs/mario.md for the set-up")
    try:
        import gym_super_mario_bros
        from nes_py.wrappers import JoypadSpace
    except ImportError:
        raise SystemExit(
            "error: mario.py needs gym-super-mario-bros >= 9: pip install -r requirements.txt"
        ) from None
    return gym_super_mario_bros, JoypadSpace


class ActionRepeat(gym.Wrapper):
    """Each action held for `repeat` emulator frames (paper: 6), rewards summed. The observation is the
    last frame, copied: the emulator returns a view of its screen buffer, which the next frame overwrites."""

    def __init__(self, env, repeat):
        super().__init__(env)
        self.repeat = repeat

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs.copy(), info

    def step(self, action):
        total = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += reward
            if terminated or truncated:
                break
        return obs.copy(), total, terminated, truncated, info


class GrayStack(gym.ObservationWrapper):
    """RGB 240x256 -> the last 4 frames, gray 42x42 uint8 (paper; a reset repeats the first)."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0, 255, (STACK, OBS_SIZE, OBS_SIZE), np.uint8)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.frames = [common.gray_resize(obs, OBS_SIZE)] * STACK
        return np.stack(self.frames), info

    def observation(self, obs):
        self.frames = self.frames[1:] + [common.gray_resize(obs, OBS_SIZE)]
        return np.stack(self.frames)


def make_env(args, stack=True):
    """SuperMarioBros-1-1-v0: a lost life ends the episode and every episode starts at the
    beginning of the stage (the single-stage env restores its start state on reset)."""
    gym_super_mario_bros, JoypadSpace = require_mario()
    env = gym_super_mario_bros.make("SuperMarioBros-1-1-v0", disable_env_checker=True)
    env = ActionRepeat(JoypadSpace(env.unwrapped, ACTIONS), args.action_repeat)
    env = gym.wrappers.TimeLimit(env, args.episode_len)
    return GrayStack(env) if stack else env


# ---------------------------------------------------------------------------
# Expert videos: five search-based "players" that use the emulator's save states
# ---------------------------------------------------------------------------
@dataclass
class Player:
    """A style of play: how often it holds B (run), how often and how long it jumps.
    It moves in short held actions and, where it dies or gets stuck, goes back to an
    earlier save state (further back where a place keeps failing) and tries again."""

    name: str
    run: float  # chance that a move right holds B
    jump: float  # chance that the next held action is a jump
    jump_hold: tuple  # a jump holds A for this many agent steps (longer: higher)

    def next_move(self, rng):
        if rng.random() < self.jump:
            action = RIGHT_A_B if rng.random() < self.run else RIGHT_A
            return action, int(rng.integers(*self.jump_hold))
        if rng.random() < 0.04:  # a hesitation, as people make
            return (NOOP if rng.random() < 0.5 else LEFT), 1
        return (RIGHT_B if rng.random() < self.run else RIGHT), int(rng.integers(1, 5))


PLAYERS = [Player("runner", 0.95, 0.25, (3, 9)), Player("walker", 0.2, 0.25, (3, 9)),
           Player("hopper", 0.7, 0.5, (2, 6)), Player("high jumper", 0.8, 0.2, (6, 11)),
           Player("cautious", 0.5, 0.3, (3, 8))]


def search_play(env, player, rng, budget, stuck_steps=40):
    """Play 1-1 with save states: returns (actions, reached the flag, furthest x)."""
    env.reset()
    nes = env.unwrapped
    actions = []
    xs = []
    trail = []
    fails = Counter()
    best = ([], 0)
    steps = 0
    while steps < budget:
        trail.append((nes.dump_state(), len(actions)))
        action, hold = player.next_move(rng)
        moves = [action] * hold
        if action in (RIGHT_A, RIGHT_A_B) and actions and actions[-1] in (RIGHT_A, RIGHT_A_B):
            # release A: a new jump needs a new press
            moves.insert(0, RIGHT_B if action == RIGHT_A_B else RIGHT)
        for move in moves:
            _, _, terminated, truncated, info = env.step(move)
            actions.append(move)
            xs.append(info["x_pos"])
            steps += 1
            if terminated or truncated:
                break
        if info["flag_get"]:
            return actions, True, info["x_pos"]
        if info["x_pos"] > best[1]:
            best = (actions.copy(), info["x_pos"])
        stuck = len(xs) > stuck_steps and xs[-1] <= xs[-stuck_steps]
        if terminated or truncated or stuck:
            place = info["x_pos"] // 32
            fails[place] += 1
            back = min(len(trail), 1 + fails[place] // 2)  # further back where a place keeps failing
            state, n = trail[-back]
            del trail[-back:], actions[n:], xs[n:]
            nes.load_state(state)
    return best[0], False, best[1]


def record(env, actions):
    """Replay actions from the start (the emulator is deterministic): the RGB frames seen,
    one per agent step, at half size (120x128)."""
    frames = [env.reset()[0]]
    for action in actions:
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        if terminated or truncated:
            break
    half = [f.reshape(120, 2, 128, 2, 3).mean((1, 3)).round().astype(np.uint8) for f in frames]  # 120 x 128
    return np.stack(half), info


def generate_videos(args, seed=12345):
    """15 videos, three per player, each one episode of 1-1: RGB frames only."""
    env = make_env(args, stack=False)
    videos = []
    report = []
    for k in range(args.n_videos):
        player = PLAYERS[k % len(PLAYERS)]
        rng = np.random.default_rng(seed + k)
        start = time.time()
        actions, flag, x = search_play(env, player, rng, args.search_budget)
        frames, info = record(env, actions)
        videos.append(frames)
        report.append(
            dict(player=player.name, x=int(info["x_pos"]), flag=bool(info["flag_get"]), frames=len(frames),
                 seconds=round(time.time() - start, 1))
        )
        print(
            f"video {k + 1}: {player.name}, x {info['x_pos']}, flag {info['flag_get']}, {len(frames)} frames"
        )
    env.close()
    return videos, report


def expert_data(args, cache):
    """Demonstration frames (gray 42x42) per video, every demo-skip-th frame; videos only. Returns them, the
    videos' key and report, and their file."""
    if args.demos:
        videos = common.load_videos(args.demos)
        for k, video in enumerate(videos):
            if (video == video[:1]).all():  # an all-black video, a still picture
                raise common.DemoError(f"{args.demos}: video {k}: its frames are all the same: is it a Super "
                                       "Mario Bros. video?")
        key = "file-" + runs.file_hash(args.demos)
        report = []
        path = args.demos
    else:
        key = videos_key(args)
        path = runs.cached(cache / f"expert_videos_{key}.npz", lambda: expert_videos(args))
        videos = common.load_videos(path)
        report = json.loads(str(common.read_npz(path, ("report",))["report"]))
    demos = [np.stack([common.gray_resize(f, OBS_SIZE) for f in v[::args.demo_skip]]) for v in videos]
    if sum(max(len(d) - 1, 0) for d in demos) < 1:
        raise common.DemoError(
            f"{args.demos or 'videos'}: too few frames for one transition at --demo-skip {args.demo_skip}"
        )
    return demos, key, report, path


def videos_key(args):
    """The generated videos' cache key: what they are made with."""
    return runs.config_hash("videos", args.n_videos, args.search_budget, args.action_repeat,
                            args.episode_len, "with report")


def expert_videos(args):
    """The players' videos as a cache file: frames padded to the longest (videos, T, H, W, 3), their
    lengths, and what each player reached (the report, as JSON)."""
    videos, report = generate_videos(args)
    return dict(frames=common.pad_episodes(videos), lengths=np.array([len(v) for v in videos]),
                report=np.array(json.dumps(report)))


def stack(frames):
    """(T, 42, 42) frames of one video -> (T, 4, 42, 42) states, as the env stacks them."""
    idx = np.maximum(np.arange(len(frames))[:, None] + np.arange(-STACK + 1, 1)[None], 0)
    return frames[idx]


# ---------------------------------------------------------------------------
# Internal model theta': the paper's 3D-CNN, 4 frames -> the next frame
# ---------------------------------------------------------------------------
class InternalModel(nn.Module):
    """Four 3-D conv layers over (time, height, width): two 2x5x5 and two 2x3x3 kernels, 32
    filters each, stride (2, 1, 1) on every second layer (paper), ReLU; a final conv
    reconstructs the next 42x42 frame (sigmoid: intensities in [0, 1]). Frames only."""

    def __init__(self, filters=32):
        super().__init__()
        f = filters
        self.net = nn.Sequential(
            nn.Conv3d(1, f, (2, 5, 5), (1, 1, 1), (1, 2, 2)), nn.ReLU(),  # time 4 -> 5
            nn.Conv3d(f, f, (2, 5, 5), (2, 1, 1), (1, 2, 2)), nn.ReLU(),  # 5 -> 3
            nn.Conv3d(f, f, (2, 3, 3), (1, 1, 1), (1, 1, 1)), nn.ReLU(),  # 3 -> 4
            nn.Conv3d(f, f, (2, 3, 3), (2, 1, 1), (1, 1, 1)), nn.ReLU(),  # 4 -> 3
            nn.Conv3d(f, 1, (3, 3, 3), 1, (0, 1, 1)), nn.Sigmoid())  # 3 -> 1: the next frame

    def forward(self, obs):  # (N, 4, 42, 42) uint8 -> (N, 42, 42) in [0, 1]
        return self.net(obs[:, None].float() / 255.0)[:, 0, 0]


def prediction_error(model, obs, next_frame):
    """e = ||s'_{t+1} - theta'(s_t)|| as a root mean square over the 42x42 pixels (intensity 0-1)."""
    device = next(model.parameters()).device
    with torch.no_grad():
        pred = model(torch.as_tensor(obs, device=device))
        target = torch.as_tensor(next_frame, device=device).float() / 255.0
        return ((pred - target) ** 2).mean((-2, -1)).sqrt().cpu().numpy()


def train_theta(args, episodes, name):
    """theta' (and the contrast curve's theta_0): the 3D-CNN on the transitions of these frame sequences,
    4 frames -> the next one."""
    common.seed_everything(0)
    x = np.concatenate([stack(d)[:-1] for d in episodes])
    y = np.concatenate([d[1:] for d in episodes]).astype(np.float32) / 255.0
    init = dict(filters=args.model_filters)
    model = InternalModel(**init)
    return common.fit_model(name, model, init, x, y, args.model_epochs, batch_size=32)


def train_internal_model(args, cache, demos, demo_key):
    """theta' (or loaded from the cache), on every video but the last, which measures its error."""
    key = runs.config_hash("internal_model", demo_key, args.demo_skip, args.model_filters,
                           args.model_epochs)
    train = demos[:-1] if len(demos) > 1 else demos
    return runs.cached(cache / f"internal_model_{key}.pt",
                       lambda: train_theta(args, train, "internal model"))


def load_model(path):
    """theta' (or theta_0) from its file (common.model_file); one line if it does not read."""
    try:
        return common.load_model(path, InternalModel)
    except Exception as err:
        raise common.DemoError(
            f"internal model {path}: not a readable model file ({type(err).__name__}); delete it "
            "and it is trained again"
        ) from None


# ---------------------------------------------------------------------------
# Reward functions; the paper's equation numbers
# ---------------------------------------------------------------------------
def hinge_reward(e, zeta):
    """psi the thresholded hinge, the paper's (17) for Mario: r = max(0, zeta - e)."""
    return np.maximum(0.0, zeta - e)


def linear_reward(e, b=0.0):
    """psi linear: r = b - e (Mario's naive first try: b = 1)."""
    return b - e


class VideoReward:
    """The internal-model reward of a rollout, one per transition: proposed (17) max(0, zeta - e), or
    ours, the contrast k(e) - k(e_0) of theta' and theta_0 (common.contrast_reward)."""

    def __init__(self, name, theta, reference=None, zeta=None, sigma2=None, bfloat16=False):
        self.name = name
        self.bfloat16 = bfloat16  # --fast
        self.device_type = next(theta.parameters()).device.type  # autocast's
        # channels-last weights: oneDNN's Conv3d is about 1.7x faster on them here, the errors the same
        # (benchmarks/README.md, "Where a run's time goes")
        self.theta = theta.to(memory_format=torch.channels_last_3d)
        self.zeta = zeta
        self.reference = None if reference is None else reference.to(memory_format=torch.channels_last_3d)
        self.sigma2 = sigma2

    def __call__(self, obs, next_frames):
        with torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.bfloat16):
            e = prediction_error(self.theta, obs, next_frames)
            if self.name == "proposed":
                return hinge_reward(e, self.zeta)  # (17) max(0, zeta - e)
            e0 = prediction_error(self.reference, obs, next_frames)
        return common.contrast_reward(e, e0, self.sigma2)


def game_reward(name, info, prev):
    """(15) Δposition, x_t - x_{t-1}, or (16) Δscore, score_t - score_{t-1}, from the emulator's
    info; clipped to [-1, 1] as noreward-rl's A3C clips every game reward."""
    key = {"position": "x_pos", "score": "score"}[name]
    return float(np.clip(info[key] - prev[key], -1.0, 1.0))


def rollout_rewards(args, name, local, rollout, reward_model=None, rng=None):
    """The run's reward r_t of every transition of one rollout, all curves made here; with the ICM loss
    for curiosity (its forward model's error is the reward). `reward_model`: a VideoReward, or GAIfO's
    (common.GAIfO), which then takes its step on the rollout; rng: the worker's numpy Generator."""
    obs = torch.as_tensor(np.stack(rollout["obs"]))
    if name in ("position", "score"):  # (15) Δposition, (16) Δscore, from the emulator's info
        infos = rollout["infos"]
        return np.array([game_reward(name, info, prev) for prev, info in zip(infos, infos[1:])]), 0.0
    if name == "curiosity":  # r = eta * 0.5 ||phi_hat(s_t, a_t) - phi(s_{t+1})||^2 (ICM)
        inverse, forward = local.icm.losses(obs[:-1], obs[1:], torch.as_tensor(rollout["actions"]))
        icm_loss = args.icm_loss_scale * ((1 - args.icm_beta) * inverse + args.icm_beta * forward.mean())
        return args.icm_eta * forward.detach().numpy(), icm_loss
    if name == "gaifo":  # r = log D - log(1 - D) of the current shared D, then D's step on this rollout
        # (GAIfO: Beyond the paper)
        return reward_model.relabel(transition(obs), rng=rng).numpy(), 0.0
    return reward_model(obs[:-1].numpy(), obs[1:, -1].numpy()), 0.0  # (17) proposed, or the contrast


def rollout_reward_model(args, run, nets, expert, device):
    """What a worker's rollout_rewards reads: the internal model(s) as a VideoReward (proposed: zeta;
    contrast: theta_0 and sigma^2), GAIfO's shared D with an Adam whose state is shared too (Hogwild),
    or None (the game's rewards, curiosity)."""
    if run.reward in ("proposed", "contrast"):
        model = load_model(run.model_file).to(device)
        reference = load_model(run.reference_file).to(device) if run.reference_file else None
        return VideoReward(run.reward, model, reference, **run.constants(), bfloat16=args.job.fast)
    if "d" in nets:  # GAIfO's
        d, d_state = nets["d"]
        return common.GAIfO(d, (expert,), args.gaifo_gp, opt=shared_adam(d, d_state, common.GAIFO_LR))
    return None


# ---------------------------------------------------------------------------
# RL: A3C (Hogwild) with an LSTM actor-critic, and the curiosity module (ICM)
# ---------------------------------------------------------------------------
def conv_head(channels=STACK):
    """noreward-rl's "universe" head: four 3x3 convs, stride 2, 32 filters, ELU; 42x42 -> 3x3x32 = 288."""
    layers = []
    for c in (channels, 32, 32, 32):
        layers += [nn.Conv2d(c, 32, 3, 2, 1), nn.ELU()]
    return nn.Sequential(*layers, nn.Flatten())


class ICM(nn.Module):
    """Pathak et al. (2017): features phi (conv head), an inverse model (phi_t, phi_t+1) -> a_t
    and a forward model (phi_t, a_t) -> phi_t+1; the forward error is the curiosity."""

    def __init__(self):
        super().__init__()
        n = len(ACTIONS)
        self.phi = conv_head()
        self.inverse = nn.Sequential(nn.Linear(2 * 288, 256), nn.ReLU(), nn.Linear(256, n))
        self.forward_model = nn.Sequential(nn.Linear(288 + n, 256), nn.ReLU(), nn.Linear(256, 288))

    def losses(self, obs, next_obs, actions):
        """Inverse loss (cross-entropy, mean) and forward loss 0.5 ||phi_hat - phi||^2 per transition."""
        f1 = self.phi(obs.float() / 255.0)
        f2 = self.phi(next_obs.float() / 255.0)
        inverse = F.cross_entropy(self.inverse(torch.cat([f1, f2], 1)), actions)
        pred = self.forward_model(torch.cat([f1, F.one_hot(actions, len(ACTIONS)).float()], 1))
        return inverse, 0.5 * ((pred - f2) ** 2).sum(1)


class ActorCritic(nn.Module):
    """Conv head, an LSTM core of 256 cells, policy logits over the 14 actions and a value; for
    the curiosity curve also the ICM, trained with it."""

    def __init__(self, curiosity=False):
        super().__init__()
        self.head = conv_head()
        self.lstm = nn.LSTMCell(288, 256)
        self.pi = nn.Linear(256, len(ACTIONS))
        self.v = nn.Linear(256, 1)
        self.icm = ICM() if curiosity else None

    def forward(self, obs, hc=None):  # obs (1, 4, 42, 42) uint8
        h, c = self.lstm(self.head(obs.float() / 255.0), hc)
        return self.pi(h), self.v(h)[:, 0], (h, c)


def shared_adam_state(model):
    """Adam's state for every parameter, its step counter included, in shared memory."""
    return [{"step": torch.zeros(()).share_memory_(), "exp_avg": torch.zeros_like(p).share_memory_(),
             "exp_avg_sq": torch.zeros_like(p).share_memory_()} for p in model.parameters()]


def shared_adam(model, state, lr):
    """An Adam over the shared model whose moments and step counter are the shared tensors:
    every worker's step advances the same state (Hogwild, no lock)."""
    optimizer = torch.optim.Adam(model.parameters(), lr, foreach=False)
    for p, s in zip(model.parameters(), state):
        optimizer.state[p] = s
    return optimizer


def a3c_loss(args, rollout, rewards, bootstrap):
    """The A3C loss of one rollout: n-step returns R_t = r_t + gamma R_{t+1} (R_n = the bootstrap value),
    advantage R_t - V(s_t), policy gradient, value regression and entropy bonus. Returns the loss and
    the sums of its terms (policy_loss, value_loss, entropy) for metrics.csv."""
    logps = torch.stack(rollout["logp"])
    values = torch.stack(rollout["value"])
    entropy = torch.stack(rollout["entropy"])
    returns = []
    R = bootstrap
    for r in rewards[::-1]:
        R = float(r) + args.gamma * R
        returns.append(R)
    advantage = torch.tensor(returns[::-1], dtype=torch.float32) - values
    policy_loss = -(logps * advantage.detach()).sum()
    value_loss = 0.5 * (advantage ** 2).sum()
    loss = policy_loss + value_loss - args.entropy_coef * entropy.sum()
    return loss, tuple(torch.stack([policy_loss, value_loss, entropy.sum()]).detach().tolist())


def a3c_worker(rank, args, run, nets, expert, counter, stats, stop):
    """One Hogwild worker: rollouts on its own emulator, gradients applied to the shared model; the
    sums of each interval's rewards and loss terms go to `stats` for the evaluator's metrics.csv. `nets`:
    {"model": (the shared ActorCritic, its Adam's shared state)}, and GAIfO's D as "d"; `expert`: GAIfO's
    expert transitions."""
    common.seed_everything(run.seed * 1000 + rank)
    env = make_env(args)
    local = ActorCritic(run.reward == "curiosity")
    shared, adam_state = nets["model"]
    optimizer = shared_adam(shared, adam_state, args.learning_rate)
    reward_model = rollout_reward_model(args, run, nets, expert, runs.pick_device(args.job.device))
    if "d" in nets:  # DAC: a lost life leads to the absorbing state, which D scores (GAIfO)
        env = common.AbsorbingState(env)
    rng = np.random.default_rng(run.seed * 1000 + rank)  # the expert transitions D is shown
    obs, info = env.reset()
    hc = None
    done = False
    while not stop.is_set() and counter.value < args.total_timesteps:
        local.load_state_dict(shared.state_dict())
        hc = None if hc is None else (hc[0].detach(), hc[1].detach())
        rollout = {"obs": [obs], "infos": [info], "actions": [], "logp": [], "value": [], "entropy": []}
        for _ in range(args.rollout_len):
            logits, value, hc = local(torch.as_tensor(obs[None]), hc)
            dist = torch.distributions.Categorical(logits=logits[0])
            action = dist.sample()
            obs, _, terminated, truncated, info = env.step(int(action))
            done = terminated or truncated
            for key, v in (("obs", obs), ("infos", info), ("actions", int(action)),
                           ("logp", dist.log_prob(action)), ("value", value[0]), ("entropy", dist.entropy())):
                rollout[key].append(v)
            if done:
                break
        with torch.no_grad():  # a lost life ends the return; a cut episode (time limit) is bootstrapped
            bootstrap = 0.0 if done and not truncated else float(local(torch.as_tensor(obs[None]), hc)[1])
        rewards, icm_loss = rollout_rewards(args, run.reward, local, rollout, reward_model, rng)
        loss, terms = a3c_loss(args, rollout, rewards, bootstrap)
        loss = icm_loss + loss
        local.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(local.parameters(), 40.0)  # noreward-rl: 40
        for lp, sp in zip(local.parameters(), shared.parameters()):
            sp.grad = lp.grad
        optimizer.step()
        n = len(rollout["actions"])
        with counter.get_lock():
            counter.value += n
        accuracy = (reward_model.accuracy * n).tolist() if "d" in nets else []  # D's, a step: GAIfO's
        with stats.get_lock():  # run plumbing: the interval's sums, for the evaluator's metrics.csv
            for i, v in enumerate((n, float(np.sum(rewards)), *terms, *accuracy)):
                stats[i] += v
        if done:
            obs, info = env.reset()
            hc = None
            done = False
    env.close()


# what the workers sum over each evaluation interval, for the evaluator's metrics.csv
STATS = ["steps", "reward", "policy_loss", "value_loss", "entropy"]
EVALUATIONS = ["step", "score", "flag", "snapshot_step", "reward_mean", "policy_loss", "value_loss",
               "entropy", "seconds", "sps"]  # metrics.csv's columns (seconds, sps: in timing.csv)


def worker_stats(nets):
    """STATS, and a GAIfO run's D accuracy (common.GAIfO.columns), summed a step."""
    return STATS + list(common.GAIfO.columns) * ("d" in nets)


def evaluations(nets):
    """EVALUATIONS, and a GAIfO run's D accuracy (the mean over the interval's steps)."""
    return EVALUATIONS + list(common.GAIfO.columns) * ("d" in nets)


def greedy_episode(env, ac, stuck_limit=200, frames=None, stop=None):
    """Score: the furthest x Mario reaches with greedy actions. Game and policy are deterministic: one
    episode is the evaluation; it ends after `stuck_limit` steps without a new furthest x. `frames`: a list
    that gets the NES screen at half size after every step. `stop` set (Ctrl-C): None at once."""
    obs, info = env.reset()
    hc = None
    since = 0
    best = info["x_pos"]
    with torch.no_grad():
        while stop is None or not stop.is_set():
            logits, _, hc = ac(torch.as_tensor(obs[None]), hc)
            obs, _, terminated, truncated, info = env.step(int(logits.argmax()))
            if frames is not None:
                frames.append(env.unwrapped.screen[::2, ::2].copy())
            best, since = (info["x_pos"], 0) if info["x_pos"] > best else (best, since + 1)
            if terminated or truncated or since >= stuck_limit:
                return best, bool(info["flag_get"])


def a3c_evaluator(args, run, nets, counter, stats, stop, resumed):
    """A3C's test(): each time the workers pass eval-every steps, a greedy episode of a snapshot of the
    shared policy; its row in metrics.csv, with the interval's mean reward and losses a step (the workers'
    `stats`); and a checkpoint of the snapshot, nets and Adams, to resume from (Hogwild is not
    deterministic: a resumed run goes on from a snapshot). `resumed`: (step, values) of that checkpoint,
    or None."""
    env = make_env(args)
    local = {"model": ActorCritic(run.reward == "curiosity")}  # the shared nets' copies, to snapshot into
    if "d" in nets:
        local["d"] = Discriminator()
    first_step, saved = resumed or (-1, {"seconds": 0.0})
    log = runs.MetricsLog(run.out, evaluations(nets), timing=("seconds", "sps"),
                          resume_step=first_step if resumed else None)
    start = time.time() - saved["seconds"]
    last_step = counter.value
    last_time = time.time()
    every = sorted(set(range(0, args.total_timesteps, args.eval_every)) | {args.total_timesteps})
    for step in [s for s in every if s > first_step]:
        while counter.value < step and not stop.is_set():
            time.sleep(0.05)
        if counter.value < step:
            return  # stopped: the rows so far and the last checkpoint stay
        snapshot_step = counter.value  # the shared nets, their Adams' states and the interval's sums now
        now = time.time()
        adam = {}
        for name, (net, state) in nets.items():
            local[name].load_state_dict(net.state_dict())
            adam[name] = [{k: v.clone() for k, v in s.items()} for s in state]
        with stats.get_lock():
            sums = dict(zip(worker_stats(nets), stats[:]))
            stats[:] = [0.0] * len(sums)
        steps = sums.pop("steps") or float("nan")
        means = {"reward_mean" if k == "reward" else k: v / steps for k, v in sums.items()}
        episode = greedy_episode(env, local["model"], args.eval_patience, stop=stop)
        if episode is None:
            return  # stopped in the episode: its row is not written
        x, flag = episode
        seconds = now - start
        sps = (snapshot_step - last_step) / max(now - last_time, 1e-9)
        log.log(step=step, score=float(x), flag=int(flag), snapshot_step=snapshot_step, **means,
                seconds=round(seconds, 1), sps=sps)
        if step < args.total_timesteps:
            runs.save_checkpoint(run.out, step, local, {}, adam=adam, counter=snapshot_step, seconds=seconds)
        last_step = snapshot_step
        last_time = now
    log.finish()
    env.close()


def in_child(name, errors, stop, fn, *args):
    """fn(*args) in an A3C process: Ctrl-C is the parent's, which stops it through `stop`; an error goes to
    `errors` with its traceback, and sets `stop` for the others."""
    try:
        runs.init_child()
        fn(*args)
    except BaseException:
        errors.put(f"{name}: {traceback.format_exc()}")
        stop.set()


def train_run(args, run, learnt_reward=None):
    """Step 2 of Algorithm 1 for one (reward, seed) run: Hogwild A3C, `workers` processes (a3c_worker) that
    share one actor-critic and its Adam, and the evaluator (a3c_evaluator), started and joined as
    minimalRL's are. An error in any of them, one killed, or Ctrl-C stops them all, in one line; the
    evaluated rows stay on disk. learnt_reward(args, run): for a reward learnt during the run (gaifo_for,
    Beyond the paper), its shared nets ({name: (net, Adam state)}) and the expert transitions it reads."""
    ctx = runs.worker_context(["gym_super_mario_bros"])  # its processes start in 0.02 s
    common.seed_everything(run.seed)
    shared = ActorCritic(run.reward == "curiosity").share_memory()
    nets = {"model": (shared, shared_adam_state(shared))}  # name -> (net, its Adam's state), all shared
    expert = None
    if learnt_reward:  # GAIfO's D (Beyond the paper), shared as the model is, and what it reads
        learnt, expert = learnt_reward(args, run)
        nets.update(learnt)
    counter = ctx.Value("l", 0)
    # a stopped run resumes from the shared nets and Adams of its last evaluation (benchmarks/README.md,
    # "Resume"); the workers' emulators start the level again
    written = [c for c in evaluations(nets) if c not in ("seconds", "sps")]  # metrics.csv's header, checked
    modules = {name: net for name, (net, _) in nets.items()}
    resumed = runs.load_checkpoint(run.out, modules, {}, columns=written)
    if resumed:
        for name, (_, state) in nets.items():
            for s, saved in zip(state, resumed[1]["adam"][name]):
                for k, v in saved.items():
                    s[k].copy_(v)
        counter.value = resumed[1]["counter"]
    stats = ctx.Array("d", len(worker_stats(nets)))
    stop = ctx.Event()
    errors = ctx.Queue()
    jobs = {f"worker {rank}": (a3c_worker, rank, args, run, nets, expert, counter, stats, stop)
            for rank in range(args.job.workers)}
    jobs["evaluator"] = (a3c_evaluator, args, run, nets, counter, stats, stop, resumed)
    runs.one_blas_thread_per_child()
    processes = [ctx.Process(target=in_child, args=(name, errors, stop, *job), daemon=True)
                 for name, job in jobs.items()]
    for p in processes:
        p.start()
    name = f"{run.reward} seed {run.seed}"
    seen = 0
    try:  # minimalRL's `for p in processes: p.join()`, watching them and the progress bar the while
        while True:
            running = any(p.is_alive() for p in processes)  # then one more look at errors and exit codes
            time.sleep(0.2)
            runs.report_progress(min(counter.value, args.total_timesteps) - seen)
            seen = min(counter.value, args.total_timesteps)
            if not errors.empty():
                raise RuntimeError(f"{name}: {errors.get()}")
            died = [p.exitcode for p in processes if p.exitcode not in (None, 0)]  # killed: it said nothing
            if died:  # the others would wait for it for good (the evaluator, for steps that never come)
                raise SystemExit(f"error: {name}: an A3C process died (exit code {died[0]}: killed, or "
                                 "out of memory?); finished runs are kept, the same command resumes this one "
                                 "from its last checkpoint")
            if not running:
                break
    finally:
        stop.set()
        for p in processes:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join()
    if args.job.gif:
        save_gif(shared, args, Path(run.out) / "policy.gif")


# ---------------------------------------------------------------------------
# The figure, and main: videos -> internal model -> its reward analysed -> every curve -> the figure
# ---------------------------------------------------------------------------
def prepare_reward(args, cache, exp_dir):
    """The internal model theta' (trained or cached), theta_0 where the contrast curve is asked for,
    and the rewards' analysis (zeta, sigma^2) once per pair of models; returns the models each curve reads
    with their constants, and the videos' report; with --demos, renderer_gap.md too (Beyond the paper).
    Without a curve that reads theta' (proposed, contrast), neither it nor the analysis is made: GAIfO and
    BCO read the videos alone."""
    demos, demo_key, report, demo_file = expert_data(args, cache)
    inputs = {name: dict(demo_file=demo_file) for name in ("gaifo", "bco")}  # the videos, for config.json
    if not {"proposed", "contrast"} & set(args.rewards) and not args.job.plot_reward:
        return inputs, report
    path = train_internal_model(args, cache, demos, demo_key)
    reference = train_reference(args, cache, demos) if "contrast" in args.rewards else None  # ours
    names = [path.name, reference.name if reference else ""]
    analysis = exp_dir / "reward_analysis.json"
    results = common.read_if_whole(common.read_json, analysis, {})
    if results.get("models") != names or args.job.plot_reward:
        device = runs.pick_device(args.job.device)
        model = load_model(path).to(device)
        theta0 = load_model(reference).to(device) if reference else None
        picture = exp_dir / "reward_series.png"
        this_game = this_games_expert(args, cache) if args.demos else None  # videos from elsewhere: the gap
        results = dict(analyse_rewards(args, model, demos, theta0, picture, this_game), models=names)
        print(write_analysis(exp_dir, args, report, results, sum(len(d) - 1 for d in demos[:-1])))
        if this_game is not None:
            write_renderer_gap(exp_dir, args, results["renderer_gap"])
    inputs["proposed"] = dict(model_file=path, zeta=results["zeta"])  # what each curve's reward reads
    if reference:
        inputs["contrast"] = dict(model_file=path, reference_file=reference, sigma2=results["sigma2"])
    return inputs, report


def train_curve(args, run):
    """One (reward, seed) run of the figure: BCO learns by cloning (Beyond the paper); every other curve
    by train_run's A3C, GAIfO's with its discriminator learnt alongside."""
    if run.reward == "bco":
        return train_bco(args, run)
    return train_run(args, run, gaifo_for if run.reward == "gaifo" else None)


def main(args):
    if not args.job.plot_only:
        require_mario()  # on an older Python: one line, before anything is written
    exp_dir = runs.experiment_dir(args, "mario.py")  # this script's (script.txt): another's is refused
    run_inputs = {}  # curve -> the files and constants its runs read (runs.Run's fields)
    if not args.job.plot_only:
        torch.set_num_threads(runs.cpus())
        run_inputs, report = prepare_reward(args, Path(args.job.run_dir) / "cache" / "mario", exp_dir)
        if args.job.plot_reward:
            print(f"wrote {exp_dir / 'reward_series.png'}")
            return
        common.atomic_write(exp_dir / "videos.json", lambda tmp: Path(tmp).write_text(json.dumps(report)))
    planned = [] if args.job.plot_only else runs.plan_runs(exp_dir, args, run_inputs)
    if not runs.launch(args, planned, train_curve, args.exp_name, one_at_a_time=True):
        return  # submitted to SLURM: --plot-only draws the figure once the jobs have finished
    finished = plots.gather_runs(exp_dir, args.rewards, lambda curve: runs.settings(args, curve))
    if not finished:
        raise SystemExit(f"error: no finished runs under {exp_dir}")
    videos = common.read_if_whole(common.read_json, exp_dir / "videos.json", [])
    levels = {"expert videos (mean x)": float(np.mean([v["x"] for v in videos]))} if videos else {}
    text = plots.plot_and_summarise(
        exp_dir, finished, LABELS, levels, "x position reached",
        "Super Mario Bros. 1-1: performance of A3C with each reward", lower_is_better=False,
        bounds=(0.0, np.inf), compare=("position", STATE_ONLY, START_X), xlabel="agent steps",
        note=f"Score: the furthest x of one greedy episode (deterministic), after {args.total_timesteps} "
             f"agent steps of A3C with {args.job.workers} workers. reward_analysis.md: the internal model's "
             "reward on expert and random play.")
    rows = [f"| {LABELS[name]} | {scores.mean():.0f} | {scores[:, :len(steps) // 2 + 1].mean():.0f} |"
            for name, (steps, scores) in finished.items()]
    text += (
        "\nHow fast each curve learns: x reached, averaged over the evaluations (and seeds)\n\n| curve | all "
        "evaluations | the first half of the run |\n|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    common.atomic_write(exp_dir / "summary.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    print(f"wrote {exp_dir / 'figure.png'} and {exp_dir / 'summary.md'}")


# ---------------------------------------------------------------------------
# Beyond the paper: the contrast curve's theta_0 (ours), the reward analysis, the state-only peers
# GAIfO and BCO (Torabi, Warnell, Stone 2018), the policy's GIF
# ---------------------------------------------------------------------------
def train_reference(args, cache, demos):
    """theta_0 of the contrast curve: theta's 3D-CNN, input, target (the next frame) and training,
    on random play from the start, as many transitions as theta had."""
    n_transitions = sum(len(d) - 1 for d in (demos[:-1] if len(demos) > 1 else demos))
    key = runs.config_hash("contrast_theta0", args.model_filters, args.model_epochs, n_transitions,
                           args.action_repeat, args.episode_len, args.demo_skip)
    return runs.cached(cache / f"contrast_theta0_{key}.pt",
                       lambda: train_theta0(args, cache, n_transitions))


def train_theta0(args, cache, n_transitions):
    """theta_0 on frames of random play (random_play, cached like the videos)."""
    key = runs.config_hash("random_frames", n_transitions, args.action_repeat, args.episode_len,
                           args.demo_skip)
    path = runs.cached(cache / f"random_frames_{key}.npz", lambda: random_play(args, n_transitions))
    saved = common.read_npz(path, ("frames", "lengths"))  # each array decompressed once
    frames, lengths = saved["frames"], saved["lengths"]
    episodes = [frames[k, :m].copy() for k, m in enumerate(lengths)]
    return train_theta(args, episodes, "contrast theta_0")


def random_play(args, n_transitions, seed=54321):
    """Episodes of uniformly random actions from the start of 1-1 (theta_0's data: no expert), made
    into gray 42x42 frames as the videos are, every demo-skip-th frame, until they hold n_transitions:
    the arrays of a cache file, as the videos are cached."""
    env = make_env(args, stack=False)
    rng = np.random.default_rng(seed)
    episodes = []
    while sum(len(e) - 1 for e in episodes) < n_transitions:
        frames, _ = record(env, rng.integers(len(ACTIONS), size=args.episode_len))
        episodes.append(np.stack([common.gray_resize(f, OBS_SIZE) for f in frames[::args.demo_skip]]))
    env.close()
    return dict(lengths=np.array([len(e) for e in episodes]), frames=common.pad_episodes(episodes))


def play(env, policy, episodes=1, steps=None, seed=0):
    """The transitions (s_t, next frame) of episodes of `policy` (obs, rng -> action), and the x reached."""
    rng = np.random.default_rng(seed)
    obs_t = []
    next_frames = []
    xs = []
    for _ in range(episodes):
        states = [env.reset()[0]]
        for _ in range(steps or 10 ** 9):
            obs, _, terminated, truncated, info = env.step(policy(states[-1], rng))
            states.append(obs)
            if terminated or truncated:
                break
        obs_t.append(np.stack(states[:-1]))
        next_frames.append(np.stack(states[1:])[:, -1])
        xs.append(info["x_pos"])
    return (np.concatenate(obs_t), np.concatenate(next_frames)), xs


def errors_of(model, transitions):
    """prediction_error over many transitions, 256 at a time."""
    obs, next_frames = transitions
    return np.concatenate([prediction_error(model, obs[i:i + 256], next_frames[i:i + 256])
                           for i in range(0, len(obs), 256)])


def analyse_rewards(args, model, demos, reference=None, picture=None, this_game=None):
    """zeta from standing still at the start (paper): the smallest error of the first 100 NOOP steps,
    so that standing still earns nothing; then the rewards on held-out expert transitions, random
    play and 300 steps of standing still. With theta_0 (`reference`), the contrast reward too, its
    sigma^2 from theta's errors on the held-out video (common.contrast_sigma2). `picture`: a PNG file for
    each reward step by step along the three (plot_reward_series). `this_game` (with --demos): the gray
    frames of one of this emulator's expert videos, for renderer_gap."""
    env = make_env(args)
    held_out = demos[-1]
    sets = {"expert": (stack(held_out)[:-1], held_out[1:]),
            "still": play(env, lambda obs, rng: NOOP, steps=300)[0]}
    sets["random"], random_x = play(
        env, lambda obs, rng: int(rng.integers(len(ACTIONS))), args.random_episodes
    )
    env.close()
    expert = errors_of(model, sets["expert"])
    still = errors_of(model, sets["still"])
    random_errors = errors_of(model, sets["random"])
    zeta = float(still[:100].min())
    # the error of predicting "nothing moves" (the last frame again)
    copy_last = np.sqrt((((held_out[:-1].astype(float) - held_out[1:]) / 255.0) ** 2).mean((1, 2)))
    out = {"zeta": zeta,
           "expert_error_median": float(np.median(expert)),
           "random_error_median": float(np.median(random_errors)),
           "still_error_median": float(np.median(still)),
           "expert_copy_last_median": float(np.median(copy_last)),
           "random_play_x_mean": float(np.mean(random_x)),
           "random_play_x_max": int(np.max(random_x))}
    per_step = {"proposed": [hinge_reward(e, zeta) for e in (expert, random_errors, still)],
                "naive": [linear_reward(e, 1.0) for e in (expert, random_errors, still)]}  # 1 - e
    if reference is not None:
        sigma2 = common.contrast_sigma2(expert)
        out["sigma2"] = sigma2
        e0 = [errors_of(reference, sets[k]) for k in ("expert", "random", "still")]
        out["reference_error_median"] = {
            k: float(np.median(v)) for k, v in zip(("expert", "random", "still"), e0)
        }
        key_of = {label: key for key, label in RANKED.items()}
        rows = common.contrast_analysis_rows([expert, random_errors, still], e0, sigma2)  # as every script's
        per_step.update({key_of[label]: v for label, v in rows.items()})
    for name, (re, rr, rs) in per_step.items():
        out[name] = {"expert_mean": float(re.mean()), "random_mean": float(rr.mean()),
                     "margin": float(re.mean() - rr.mean()), "auc": float((re[:, None] > rr[None, :]).mean()),
                     "auc_ties_half": common.auc(re, rr), "standing_still_300_steps": float(rs.sum())}
    out["ranking_table"] = common.ranking_table(
        {RANKED[k]: v for k, v in per_step.items()}, nothing="standing still"
    )
    if picture is not None:
        plot_reward_series(picture, {RANKED[k]: per_step[k] for k in ("naive", "proposed", "contrast")
                                     if k in per_step})
    if this_game is not None:  # --demos: theta's error and the rewards in this emulator (renderer_gap)
        own = (stack(this_game)[:-1], this_game[1:])
        errors = {"the held-out video given": expert, "this emulator's expert": errors_of(model, own),
                  "random play": random_errors, "standing still": still}
        errors0 = None
        if reference is not None:
            errors0 = dict(zip(errors, (e0[0], errors_of(reference, own), e0[1], e0[2])))
        look = np.sqrt(np.mean((np.median(np.concatenate(demos), 0) - np.median(this_game, 0)) ** 2)) / 255
        out["renderer_gap"] = renderer_gap(errors, errors0, zeta, out.get("sigma2"), float(look))
    return out


def plot_reward_series(path, per_step):
    """per_step: {reward: (per-step rewards of the held-out expert video, of random play, of standing
    still)}, one panel a reward, the three on one time axis (random play's first steps as many as the
    longer of the other two; its mean over all of them)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(per_step), 1, figsize=(12, 2.3 * len(per_step)), squeeze=False, sharex=True)
    for ax, (label, (expert, random_steps, still)) in zip(axes[:, 0], per_step.items()):
        steps = max(len(expert), len(still))
        for rewards, name, color in ((expert, "held-out expert video", "tab:green"),
                                     (random_steps, "random play", "tab:gray"),
                                     (still, "standing still", "tab:red")):
            ax.plot(rewards[:steps], color=color, lw=0.8, label=f"{name} (mean {np.mean(rewards):.3f})")
        ax.set_title(label, fontsize=9)
        ax.set_ylabel("reward a step", fontsize=8)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False)  # off the data
    axes[-1, 0].set_xlabel("agent step (6 game frames)")
    fig.tight_layout()
    common.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80, format="png"))
    plt.close(fig)


RANKED = {"proposed": "proposed (17) max(0, -e + zeta)",
          "naive": "naive -e + 1",
          "contrast": "contrast, as trained: k(e) - k(e_0)",
          "theta_alone": "theta alone: k(e) = exp(-e^2 / 2 sigma^2)",
          "log_likelihood_ratio": "log-likelihood ratio (e_0^2 - e^2) / 2 sigma^2",
          "tanh_log_likelihood_ratio": "tanh of the log-likelihood ratio"}


def write_analysis(exp_dir, args, report, r, train_frames):
    lines = [
        "# Super Mario Bros. 1-1: the internal-model reward from the videos\n",
        "| video | player | x reached | " "flag | frames |",
        "|---|---|---|---|---|",
    ] + [f"| {i + 1} | {v['player']} | {v['x']} | {v['flag']} | " f"{v['frames']} |"
         for i, v in enumerate(report)]
    lines += [
        "",
        f"Internal model: trained on {train_frames} transitions; error e (RMS per pixel, intensities 0-1), "
        f"median: held-out video {r['expert_error_median']:.4f} (predicting 'nothing moves' instead: "
        f"{r['expert_copy_last_median']:.4f}), standing still {r['still_error_median']:.4f}, random play "
        f"{r['random_error_median']:.4f} (random play reaches x {r['random_play_x_mean']:.0f} on average, "
        f"{r['random_play_x_max']} at most).",
        "",
        f"zeta (standing still at the start, calibrated): {r['zeta']:.4f} (paper: 0.025)",
        "",
        "| reward | held-out expert (mean per step) | random play | margin | expert > random (AUC) | "
        "standing "
        "still, 300 steps (sum) |",
        "|---|---|---|---|---|---|",
    ]
    for name, label in RANKED.items():
        if name in r:
            lines.append(f"| {label} | {r[name]['expert_mean']:.4f} | {r[name]['random_mean']:.4f} | "
                         f"{r[name]['margin']:.4f} | {r[name]['auc']:.3f} | "
                         f"{r[name]['standing_still_300_steps']:.3f} |")
    if "sigma2" in r:
        lines += [
            "",
            f"Contrast: sigma = {np.sqrt(r['sigma2']):.4f} (root median squared error of theta, held-out "
            f"video); theta_0's median error: held-out video {r['reference_error_median']['expert']:.4f}, "
            f"random play {r['reference_error_median']['random']:.4f}, standing still "
            f"{r['reference_error_median']['still']:.4f}.",
        ]
    lines += ["",
              "The same rewards in the table every script writes (AUC with ties counted half; the AUC above "
              "counts a tie as a loss):",
              "",
              r["ranking_table"]]
    text = "\n".join(lines) + "\n"
    common.atomic_write(exp_dir / "reward_analysis.md", lambda tmp: Path(tmp).write_text(text))
    common.atomic_write(
        exp_dir / "reward_analysis.json", lambda tmp: Path(tmp).write_text(json.dumps(r, indent=1))
    )
    return text


def this_games_expert(args, cache):
    """With --demos: one of this emulator's expert videos, gray 42x42 (renderer_gap): the last generated
    video where they are cached, else one that the first player makes (search_budget steps), cached."""
    path = cache / f"expert_videos_{videos_key(args)}.npz"
    if not path.exists():
        one = replace(args, n_videos=1)
        path = runs.cached(cache / f"expert_videos_{videos_key(one)}.npz", lambda: expert_videos(one))
    return np.stack([common.gray_resize(f, OBS_SIZE) for f in common.load_videos(path)[-1]])


GAP_LOOK = 0.015  # the videos' median frame this far (RMS, intensities 0-1) from this emulator's: flagged
GAP_RATIO = 1.5  # theta's error on this emulator's expert over that on the held-out video given: flagged


def renderer_gap(errors, errors0, zeta, sigma2, look):
    """With --demos (videos recorded elsewhere), before any RL: theta's median error and the mean rewards on
    the held-out video given, this emulator's expert video, random play and standing still. Flagged where
    the videos do not look like this emulator's (`look`: the RMS difference of the two videos' median gray
    frames, the screen without what moves: over GAP_LOOK) or theta predicts this emulator's expert frames
    GAP_RATIO times worse than the held-out video's: a next-frame model learns the videos' look, and its
    reward in the emulator then says little of expert play. {"rows": {set: {"error", "proposed",
    "contrast"?}}, "look", "ratio", "flagged"}."""
    rows = {}
    for name, e in errors.items():
        rows[name] = {"error": float(np.median(e)), "proposed": float(hinge_reward(e, zeta).mean())}
        if errors0 is not None:
            rows[name]["contrast"] = float(common.contrast_reward(e, errors0[name], sigma2).mean())
    ratio = rows["this emulator's expert"]["error"] / rows["the held-out video given"]["error"]
    return {"rows": rows, "look": look, "ratio": ratio, "flagged": bool(look > GAP_LOOK or ratio > GAP_RATIO)}


def write_renderer_gap(exp_dir, args, gap):
    """renderer_gap's table as renderer_gap.md (and printed), with a warning where it is flagged."""
    names = list(gap["rows"])

    def row(label, key, form):
        return f"| {label} | " + " | ".join(format(gap["rows"][n][key], form) for n in names) + " |"

    lines = [f"# Super Mario Bros.: your videos' reward in the emulator the agent trains in\n\n{args.demos}: "
             "theta's prediction error e and the rewards per transition on the held-out video given, beside "
             "one of this emulator's expert videos, random play and standing still; before any RL.\n",
             "| | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|",
             row("theta's error e, median", "error", ".4f"), row("proposed (17), mean", "proposed", ".4g")]
    if "contrast" in gap["rows"][names[0]]:
        lines.append(row("contrast, mean", "contrast", ".4g"))
    lines.append(f"\nThe videos' median frame against this emulator's: {gap['look']:.4f} RMS (flagged "
                 f"above {GAP_LOOK}); theta's error on this emulator's expert: {gap['ratio']:.2f} times the "
                 f"held-out video's (flagged above {GAP_RATIO}).")
    if gap["flagged"]:
        lines.append("\nWARNING: your videos do not look like this emulator's frames, or theta predicts "
                     "these much worse: drawn, cropped or timed otherwise (docs/mario.md, \"Expert "
                     "videos\"), and RL on its reward is unlikely to learn.")
    text = "\n".join(lines) + "\n"
    common.atomic_write(Path(exp_dir) / "renderer_gap.md", lambda tmp: Path(tmp).write_text(text))
    print(text)


def transition(states):
    """(T + 1, 4, 42, 42) uint8 states -> the T transitions (T, 5, 42, 42): the 4 frames of s_t and the
    newest of s_{t+1}, what D and M read (the internal model's input and target)."""
    states = torch.as_tensor(states)
    return torch.cat([states[:-1], states[1:, -1:]], 1)


def expert_transitions(demos):
    """Every transition of the expert videos (expert_data's frames), as D and M read them."""
    return torch.cat([transition(stack(d)) for d in demos])


def gaifo_for(args, run):
    """GAIfO's reward for train_run: its D, shared by the A3C workers as the model is, with its Adam's
    state ({"d": (D, state)}), and the expert transitions D is shown, those into the absorbing state
    (common.with_absorbing) after each video whose player reached the flag (the level's end)."""
    demos, _, report, _ = expert_data(args, Path(args.job.run_dir) / "cache" / "mario")
    ends = [stack(d)[-1] for d, video in zip(demos, report) if video.get("flag")]
    expert = common.with_absorbing((expert_transitions(demos),),
                                   torch.as_tensor(np.array(ends)).view(-1, STACK, OBS_SIZE, OBS_SIZE),
                                   lambda s, s_next: (torch.cat([s, s_next[:, -1:]], 1),))
    d = Discriminator().share_memory()
    return {"d": (d, shared_adam_state(d))}, expert[0].share_memory_()


class TransitionNet(nn.Module):
    """The conv head over a transition's 5 frames as channels (or a state's 4), 256 ReLU units: GAIfO's D
    (one output: the logit of "an expert transition"), BCO's inverse model M or policy (14 action logits)."""

    def __init__(self, outputs, channels=STACK + 1):
        super().__init__()
        self.net = nn.Sequential(conv_head(channels), nn.Linear(288, 256), nn.ReLU(), nn.Linear(256, outputs))

    def forward(self, frames):  # uint8, or (the gradient penalty's mixes) float
        out = self.net(frames.float() / 255.0)
        return out[:, 0] if out.shape[1] == 1 else out


class Discriminator(TransitionNet):
    """GAIfO's D(s_t, s_{t+1}): the logit of "an expert transition"."""

    def __init__(self):
        super().__init__(1)


class InverseModel(TransitionNet):
    """BCO's M(s_t, s_{t+1}) -> the logits of the 14 actions."""

    def __init__(self):
        super().__init__(len(ACTIONS))


BCO_MEMORY = 20_000  # BCO keeps the agent's last 20 000 transitions (uint8: 8.8 kB each) for M


def train_bco(args, run):
    """BCO(alpha), in one process: eval_every steps of random actions; at each evaluation M, fitted on the
    agent's recent transitions (model_epochs epochs, then 2), labels the expert's, the policy is cloned from
    them and scored (greedy_episode); then eval_every steps of its own play, drawn from its softmax."""
    common.seed_everything(run.seed)
    rng = np.random.default_rng(run.seed)
    expert = expert_transitions(expert_data(args, Path(args.job.run_dir) / "cache" / "mario")[0])
    inverse = InverseModel()
    policy = TransitionNet(len(ACTIONS), channels=STACK)

    def player(obs, hc):  # the policy, called as ActorCritic is (no LSTM)
        return policy(obs), None, None

    env = make_env(args)
    obs, _ = env.reset()
    own = deque(maxlen=BCO_MEMORY)  # (transition, action)
    log = runs.MetricsLog(run.out, ["step", "score", "flag"])
    evaluations = set(range(0, args.total_timesteps, args.eval_every)) | {args.total_timesteps}
    for step in range(args.total_timesteps + 1):
        if step in evaluations:
            if step > 0:
                epochs = args.model_epochs if step <= args.eval_every else 2
                x = torch.stack([t for t, _ in own])
                y = torch.as_tensor([a for _, a in own])
                common.fit(inverse, x, y, epochs, batch_size=64, seed=step, desc="BCO inverse model",
                           loss_fn=F.cross_entropy)
                with torch.no_grad():
                    labels = torch.cat([inverse(batch).argmax(1) for batch in expert.split(512)])
                common.fit(policy, expert[:, :STACK], labels, epochs, batch_size=64, seed=step,
                           desc="BCO policy", loss_fn=F.cross_entropy)
            # scored, then its own play starts the level again
            x_reached, flag = greedy_episode(env, player, args.eval_patience)
            log.log(step=step, score=float(x_reached), flag=int(flag))
            obs, _ = env.reset()
        if step == args.total_timesteps:
            break
        if step < args.eval_every:  # before the first fit: uniformly random actions
            action = int(rng.integers(len(ACTIONS)))
        else:
            with torch.no_grad():
                p = F.softmax(policy(torch.as_tensor(obs[None]))[0].double(), 0).numpy()
            action = int(rng.choice(len(ACTIONS), p=p))
        next_obs, _, terminated, truncated, _ = env.step(action)
        own.append((transition(np.stack([obs, next_obs]))[0], action))
        obs = env.reset()[0] if terminated or truncated else next_obs
        runs.report_progress(1)
    env.close()
    if args.job.gif:
        save_gif(player, args, Path(run.out) / "policy.gif")
    log.finish()


def save_gif(ac, args, path, seconds=60):
    """The evaluation's greedy episode, its first `seconds`: one frame an agent step (`action_repeat` game
    frames at 60 a second)."""
    frames = []
    env = make_env(args)
    greedy_episode(env, ac, args.eval_patience, frames=frames)
    env.close()
    fps = 60 / args.action_repeat
    common.save_gif(path, frames[:int(seconds * fps)], fps)


if __name__ == "__main__":
    args = runs.cli(Args, PRESETS, __doc__)
    with runs.one_line_errors(args):  # a bad file, a full disk or Ctrl-C: one line, not a traceback
        main(args)
