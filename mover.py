"""Mover with obstacle: a point agent reaches a target past an obstacle, rewarded by an internal model (DDPG).

Kimura, Chaudhury, Tachibana, Dasgupta (2018), "Internal Model from Observations for
Reward Shaping", Section "Mover with Obstacle" and its figure "Performance for mover
with obstacle". `python mover.py` trains every curve of that figure and writes
runs/mover/figure.png and runs/mover/summary.md; `python mover.py --record-demos FILE`
records your own demonstrations with the mouse. docs/mover.md explains the curves.

How this file runs (its sections are in this order): 1. `main`: the demonstrator's
state-only demonstrations (`expert_data`); 2. `train_models`: Algorithm 1, step 1, theta
and theta' (cached) and each one's sigma; 3. `runs.launch` -> `train_curve` for each
(curve, seed) -> `train_run`: step 2, DDPG on the reward r_t of `ShapedReward` (equations
(9)-(11)); 4. the figure. "Beyond the paper", after `main`: the contrast's theta_0, the
reward analysis and maps, GAIfO, BCO and the GIF.
"""

import copy
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal, get_args

# torch's OpenMP threads sleep while they wait, not spin, and numpy's BLAS keeps to one thread: beside
# other work the fits and frame resizing stay fast, and no number changes (benchmarks/README.md,
# "Threads"). Read when torch and numpy load: set first.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import gymnasium as gym
import numpy as np
import pymunk
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
import plots
import runs

Curve = Literal["dense", "dense_bonus", "proposed", "proposed_pos", "contrast", "gaifo", "bco"]
CURVES = get_args(Curve)
LABELS = {"dense": "dense (9)",
          "dense_bonus": "dense (9) with an arrival bonus, a designer's",
          "proposed": "proposed, next state (10)",
          "proposed_pos": "proposed, next position (11)",
          "contrast": "contrast: theta vs random-play theta_0",
          "gaifo": "GAIfO, state-only peer",
          "bco": "BCO, state-only peer"}
STATE_ONLY = ("proposed", "proposed_pos", "contrast", "gaifo", "bco")  # learn from expert states alone


# ---------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------
@dataclass
class Args:
    preset: runs.Preset = "default"
    """starting settings, which any other flag overrides: smoke (seconds: the tests' run), lab (minutes:
    README, "Presets"), default (the figure), paper (the paper's settings where this script deviates)"""
    exp_name: str = "mover"
    """experiment name: outputs go to <run-dir>/<exp-name>/"""
    rewards: tuple[Curve | Literal["all"], ...] = ("all",)
    """curves to train, or all"""
    seeds: tuple[int, ...] = (1,)
    """seeds; each (reward, seed) is one independent run"""
    total_timesteps: int = 200_000
    """environment steps per RL run (not in the paper; docs/mover.md shows the curves over it)"""
    demos: str = ""
    """npz file of states ('states', (episodes, steps, 12), and 'lengths') instead of the generated ones"""
    record_demos: str = ""
    """open a window, record demonstrations guided with the mouse into this npz file, and exit"""
    # environment
    episode_len: int = 500
    """steps per episode at most (paper: 500)"""
    # demonstrations
    n_demos: int = 800
    """demonstrations made by the human-like demonstrator (paper: 800 human-guided)"""
    # internal models
    model_input: Literal["position", "history"] = "position"
    """what theta reads: s_t without the velocity, or the last model-window full states (paper)"""
    model_window: int = 4
    """states the LSTM sees with --model-input history"""
    model_epochs: int = 5
    """training epochs of each internal model"""
    # rewards
    sigma_quantile: float = 0.5
    """sigma of the Gaussian reward: the held-out expert error at this quantile is paid 0.5 (paper: fixed)"""
    # state-only peers
    arrival_bonus: float = 1.0
    """the curve dense_bonus, a designer's reward (not the paper's): (9), plus this at the target and minus it
    at the obstacle"""
    gaifo_gp: float = 0.0
    """weight of the gradient penalty on GAIfO's discriminator (DAC: 10; here the largest that leaves D
    separating, benchmarks/gaifo_penalty.py)"""
    curve_options: ClassVar = {"gaifo": ("gaifo_gp",), "dense_bonus": ("arrival_bonus",)}  # in their own
    # config.json alone (runs.settings)
    target_end: Literal["stay", "bootstrap", "terminal"] = "stay"
    """what reaching the target is worth in RL: stay, its step's reward for ever after, r / (1 - gamma), as
    if the agent stayed there; bootstrap, the critic's value of the state reached; terminal, nothing after
    it (the paper's: the episode ends; docs/mover.md measures the three)"""
    # DDPG
    gamma: float = 0.9
    """discount factor (not stated in the paper)"""
    tau: float = 0.005
    """target network soft-update rate"""
    actor_lr: float = 1e-4
    """actor Adam learning rate (DDPG paper)"""
    critic_lr: float = 1e-3
    """critic Adam learning rate (DDPG paper)"""
    batch_size: int = 64
    """replay minibatch size (DDPG paper)"""
    buffer_size: int = 500_000
    """replay memory (paper: 500k steps)"""
    learning_starts: int = 1000
    """uniformly random actions before learning starts"""
    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion (DDPG paper)"""
    ou_sigma: float = 0.2
    """Ornstein-Uhlenbeck noise scale (DDPG paper)"""
    # evaluation
    eval_every: int = 10_000
    """environment steps between greedy evaluations"""
    eval_episodes: int = 20
    """fixed-seed episodes per evaluation"""
    job: Annotated[runs.RunOptions, runs.RUN_FLAGS] = field(default_factory=runs.RunOptions)
    """how the runs are run (runs.RunOptions): the same flags in every script"""
    not_in_config: ClassVar = ("record_demos",)  # not in a run's config.json either (runs.settings)

    def __post_init__(self):
        runs.check_run_options(self, CURVES)
        at_least_1 = ("episode_len", "batch_size", "buffer_size", "eval_episodes", "n_demos", "model_window",
                      "model_epochs")
        runs.check_ranges(self, at_least_1, positive=("actor_lr", "critic_lr", "tau"),
                          at_least_0=("ou_theta", "ou_sigma"))
        if self.tau > 1:
            raise ValueError("--tau must be at most 1 (the fraction of the way to the network each update)")
        if not 0 < self.sigma_quantile < 1:
            raise ValueError("--sigma-quantile must be in (0, 1)")


# --preset: named starting points (README, "Presets"); a flag given on the command line overrides them.
PRESETS = {
    "smoke": dict(total_timesteps=200, learning_starts=150, eval_every=100, eval_episodes=1, n_demos=20,
                  model_epochs=1, episode_len=100),
    "lab": dict(rewards=("dense", "proposed"), seeds=(1, 2), total_timesteps=20_000, eval_every=2000,
                n_demos=400),
    "default": {},
    # the paper's input and end at the target; its sigmas belong to its units (docs/mover.md)
    "paper": dict(model_input="history", target_end="terminal"),
}

# ---------------------------------------------------------------------------
# Environment: a point agent in a walled arena, a target and a circular obstacle (pymunk)
# ---------------------------------------------------------------------------
ARENA = 100.0  # pymunk units; the state is in arena units (divided by ARENA)
AGENT_R = 2.0
TARGET_R = 3.0
OBSTACLE_R = 12.0
DT = 0.1  # 2 units per step at most
MAX_SPEED = 20.0
GAIN = 5.0
AGENT = 1  # pymunk collision types
OBSTACLE = 2
TARGET = 3
POSITION = [0, 1, 4, 5, 6, 7, 8, 9, 10, 11]  # s without the velocity


class MoverEnv(gym.Env):
    """State s = (p, p_dot, p_tgt, p_obs, p - p_tgt, p - p_obs) in arena units.

    Action a in [-1, 1]^2 is a position command (a point of the arena, as a mouse pointer
    is): the agent's velocity is set towards it, at most 2 units per step, and pymunk
    moves it, stops it at the walls and reports the contacts. Touching the obstacle
    ends the episode as a failure, touching the target as a success.
    The env's own reward is the paper's dense reward; training replaces it by the curve's.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode=None):
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (12,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.render_mode = render_mode

    def _build(self, agent, target, obstacle):
        self.space = space = pymunk.Space()
        corners = [(0, 0), (ARENA, 0), (ARENA, ARENA), (0, ARENA)]
        space.add(*[pymunk.Segment(space.static_body, a, b, 1.0)
                    for a, b in zip(corners, corners[1:] + corners[:1])])
        self.body = pymunk.Body(1.0, float("inf"))
        self.body.position = tuple(agent)
        shape = pymunk.Circle(self.body, AGENT_R)
        shape.collision_type = AGENT
        obstacle_shape = pymunk.Circle(space.static_body, OBSTACLE_R, tuple(obstacle))
        obstacle_shape.collision_type = OBSTACLE
        target_shape = pymunk.Circle(space.static_body, TARGET_R, tuple(target))
        target_shape.collision_type = TARGET
        target_shape.sensor = True
        space.add(self.body, shape, obstacle_shape, target_shape)
        self.events = set()
        space.on_collision(AGENT, OBSTACLE, begin=lambda *_: self.events.add("collision"))
        space.on_collision(AGENT, TARGET, begin=lambda *_: self.events.add("success"))
        self.target = np.array(target)
        self.obstacle = np.array(obstacle)

    def _obs(self):
        p = np.array(self.body.position)
        v = np.array(self.body.velocity) * DT
        return (np.concatenate([p, v, self.target, self.obstacle, p - self.target, p - self.obstacle]) / ARENA
                ).astype(np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        rng = self.np_random
        margin = 5.0
        while True:  # three places that do not overlap, the obstacle away from the walls
            obstacle = rng.uniform(30, 70, 2)
            agent, target = rng.uniform(8, ARENA - 8, (2, 2))
            if (np.linalg.norm(agent - obstacle) > OBSTACLE_R + AGENT_R + margin
                    and np.linalg.norm(target - obstacle) > OBSTACLE_R + TARGET_R + margin
                    and np.linalg.norm(agent - target) > 30):
                break
        self._build(agent, target, obstacle)
        return self._obs(), self._info()

    def _info(self):
        p = np.array(self.body.position)
        return {"success": "success" in self.events, "collision": "collision" in self.events,
                "distance": float(np.linalg.norm(p - self.target)) / ARENA}

    def step(self, action):
        command = (np.clip(np.asarray(action, dtype=np.float64), -1, 1) + 1) * ARENA / 2
        velocity = GAIN * (command - np.array(self.body.position))
        speed = np.linalg.norm(velocity)
        self.body.velocity = tuple(velocity * min(1.0, MAX_SPEED / max(speed, 1e-9)))
        self.space.step(DT)
        obs = self._obs()
        info = self._info()
        reward = dense_reward(obs)
        return obs, reward, info["success"] or info["collision"], False, info

    def render(self, size=200, path=()):
        """Agent blue, target red, obstacle yellow (as the paper's figure); `path`, the agent's earlier
        positions, light blue."""
        img = np.full((size, size, 3), 255, dtype=np.uint8)
        ys, xs = np.mgrid[0:size, 0:size]
        world = np.stack([(xs + 0.5), (size - ys - 0.5)], -1) * ARENA / size
        for point in path:
            col = int(point[0] * size / ARENA)
            row = int(size - point[1] * size / ARENA)
            img[max(row - 1, 0):row + 1, max(col - 1, 0):col + 1] = (150, 190, 240)
        for center, radius, color in ((self.obstacle, OBSTACLE_R, (230, 190, 30)),
                                      (self.target, TARGET_R, (220, 30, 30)),
                                      (np.array(self.body.position), AGENT_R, (40, 90, 200))):
            img[np.linalg.norm(world - center, axis=-1) < radius] = color
        return img


gym.register("InternalModelMover-v0", entry_point=MoverEnv, max_episode_steps=500)


# ---------------------------------------------------------------------------
# Human-guided demonstrations: a human-like demonstrator, and a mouse recorder
# ---------------------------------------------------------------------------
class HumanLikeDemonstrator:
    """Moves a pointer the way a person guiding the agent does: towards the target, around
    the obstacle on a side chosen at random, at a speed that drifts, wobbling sideways and
    now and then pausing. The agent follows the pointer (the position command)."""

    def __init__(self, env, rng):
        self.env = env
        self.rng = rng
        self.pointer = np.array(env.body.position)
        self.speed = rng.uniform(0.8, 1.8)  # units per step: slower than the agent's top speed
        d = env.target - self.pointer
        r = env.obstacle - self.pointer
        shorter = -np.sign(d[0] * r[1] - d[1] * r[0]) or 1.0  # the side of the obstacle nearer the line
        self.side = shorter if rng.random() < 0.8 else -shorter
        self.clearance = OBSTACLE_R + AGENT_R + rng.uniform(4.0, 8.0)
        self.wobble = np.zeros(2)
        self.pause = 0

    def heading(self):
        """Unit direction: at the target, or past the obstacle along a tangent of a circle
        of radius `clearance` around it while the straight line would come too close."""
        p = self.pointer
        tgt = self.env.target
        obs = self.env.obstacle
        d = tgt - p
        r = obs - p
        t = np.clip(r @ d / max(d @ d, 1e-9), 0, 1)
        if np.linalg.norm(p + t * d - obs) > self.clearance:
            return d / max(np.linalg.norm(d), 1e-9)
        dist = np.linalg.norm(r)
        turn = np.arcsin(min(1.0, self.clearance / dist)) + 0.1 if dist > self.clearance else np.pi / 2 + 0.3
        angle = np.arctan2(r[1], r[0]) - self.side * turn
        return np.array([np.cos(angle), np.sin(angle)])

    def __call__(self):
        if self.pause > 0:
            self.pause -= 1
        elif self.rng.random() < 0.01:
            self.pause = int(self.rng.integers(3, 15))  # hesitation
        else:
            self.speed = float(np.clip(self.speed + 0.1 * self.rng.standard_normal(), 0.6, 2.0))
            self.wobble = 0.8 * self.wobble + 0.1 * self.rng.standard_normal(2)
            step = self.heading() * min(self.speed, np.linalg.norm(self.env.target - self.pointer))
            self.pointer = np.clip(self.pointer + step + self.wobble, 1, ARENA - 1)
        return (self.pointer / (ARENA / 2) - 1).astype(np.float32)


def generate_demos(args, seed=12345):
    """Demonstrations, states only: (E, T_max, 12) padded, and lengths (E,)."""
    env = MoverEnv()
    rng = np.random.default_rng(seed)
    episodes = []
    outcomes = []
    for i in range(args.n_demos):
        states, info = demonstrate(env, seed + i, rng, args.episode_len)
        episodes.append(states)
        outcomes.append(info["success"])
    return (common.pad_episodes(episodes), np.array([len(e) for e in episodes])), np.array(outcomes)


def demonstrate(env, seed, rng, steps, straight=False):
    """One episode of the human-like demonstrator from env.reset(seed): its states and last info. `straight`:
    of the command on the target itself instead, a straight line (into the obstacle where it lies between)."""
    states = [env.reset(seed=seed)[0]]
    demonstrator = HumanLikeDemonstrator(env, rng)
    for _ in range(steps):
        obs, _, done, _, info = env.step(env.target / (ARENA / 2) - 1 if straight else demonstrator())
        states.append(obs)
        if done:
            break
    return np.stack(states), info


def random_play(args, episodes, seed, still=False):
    """Episodes of uniformly random position commands (theta_0's data: no expert), or of doing
    nothing (the command is the agent's own position, `still`); states only, a list."""
    env = MoverEnv()
    rng = np.random.default_rng(seed)
    out = []
    for i in range(episodes):
        states = [env.reset(seed=seed + i)[0]]
        for _ in range(args.episode_len):
            action = 2 * states[-1][:2] - 1 if still else rng.uniform(-1, 1, 2)
            obs, _, done, _, _ = env.step(action)
            states.append(obs)
            if done:
                break
        out.append(np.stack(states))
    return out


class DemoRecorder:
    """`--record-demos FILE`: guide the agent with the mouse pointer, episode after episode.

    Every tick steps the env with the pointer as the position command; a finished episode
    (success, collision or time limit) is appended to FILE at once (atomically) and a new
    one starts; an existing FILE is continued. Close the window to stop. Tests drive on_move and
    tick with synthetic events."""

    def __init__(self, path, args, figure=None, seed=0):
        import matplotlib.pyplot as plt

        self.path = Path(path)
        self.args = args
        self.env = MoverEnv()
        try:
            self.fig = figure or plt.figure(figsize=(5, 5))
        except ImportError as e:  # an interactive backend asked for (MPLBACKEND) but no display to open
            raise SystemExit(f"error: --record-demos needs a window and cannot open one here: {e}") from None
        self.ax = self.fig.add_axes([0, 0, 1, 1], xlim=(0, ARENA), ylim=(0, ARENA), aspect="equal")
        self.ax.set_axis_off()
        # an existing file is continued, never overwritten
        self.episodes = common.load_demos(self.path, dim=12) if self.path.exists() else []
        self.seed = seed
        self.pointer = None
        self.fig.canvas.mpl_connect("motion_notify_event", self.on_move)
        self.new_episode()

    def new_episode(self):
        obs, _ = self.env.reset(seed=self.seed + len(self.episodes))
        self.states = [obs]
        self.pointer = np.array(self.env.body.position)
        self.ax.clear()
        self.ax.set_xlim(0, ARENA), self.ax.set_ylim(0, ARENA), self.ax.set_axis_off()
        import matplotlib.patches as patches

        self.ax.add_patch(patches.Circle(self.env.obstacle, OBSTACLE_R, color="gold"))
        self.ax.add_patch(patches.Circle(self.env.target, TARGET_R, color="red"))
        self.agent = self.ax.add_patch(patches.Circle(self.env.body.position, AGENT_R, color="blue"))
        self.ax.set_title(f"episode {len(self.episodes) + 1}: guide blue to red", fontsize=9)

    def on_move(self, event):
        if event.inaxes is self.ax and event.xdata is not None:
            self.pointer = np.array([event.xdata, event.ydata])

    def tick(self):
        obs, _, done, _, info = self.env.step(self.pointer / (ARENA / 2) - 1)
        self.states.append(obs)
        self.agent.center = tuple(self.env.body.position)
        if done or len(self.states) > self.args.episode_len:
            self.episodes.append(np.stack(self.states))
            states, lengths = common.pad_episodes(self.episodes), np.array([len(e) for e in self.episodes])
            common.save_npz(self.path, states=states, lengths=lengths)
            print(f"episode {len(self.episodes)}: {'success' if info['success'] else 'failure'}, "
                  f"{len(self.states) - 1} steps; saved {len(self.episodes)} to {self.path}")
            self.new_episode()
        self.fig.canvas.draw_idle()

    def run(self):
        import matplotlib.pyplot as plt

        if plt.get_backend().lower() in ("agg", "pdf", "svg", "ps", "cairo", "template"):
            raise SystemExit(
                f"error: --record-demos needs a window, and matplotlib has no interactive backend "
                f"here ({plt.get_backend()}); run it on a desktop (or set MPLBACKEND=TkAgg)"
            )
        timer = self.fig.canvas.new_timer(interval=int(DT * 1000))
        timer.add_callback(self.tick)
        timer.start()
        plt.show()


# ---------------------------------------------------------------------------
# Internal models: theta (next state) and theta' (next position), LSTM 2 x 256
# ---------------------------------------------------------------------------
class InternalModel(nn.Module):
    """Two 256-unit LSTM layers with ReLU on their output (paper), then a linear layer.

    Reads a window of standardised inputs; predicts the standardised next state (theta)
    or next agent position (theta'); the statistics are buffers saved with the weights."""

    def __init__(self, in_dim, out_dim, in_mean, in_std, mean, std):
        super().__init__()
        self.lstm = nn.LSTM(in_dim, 256, num_layers=2, batch_first=True)
        self.head = nn.Sequential(nn.ReLU(), nn.Linear(256, out_dim))
        for name, value in (("in_mean", in_mean), ("in_std", in_std), ("mean", mean), ("std", std)):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))

    def forward(self, x):
        return self.head(self.lstm((x - self.in_mean) / self.in_std)[0][:, -1])


def prediction_error(model, x, target):
    """e = ||s'_{t+1} - theta(x)|| in units of the expert data's std."""
    with torch.no_grad():
        pred = model(torch.as_tensor(x))
        return torch.linalg.norm((torch.as_tensor(target) - model.mean) / model.std - pred, dim=-1).numpy()


OUTPUTS = {"proposed": list(range(12)), "proposed_pos": [0, 1]}  # what each model predicts


def model_windows(args, episodes):
    """(inputs, s_{t+1}) of every transition, as the models read them (--model-input)."""
    if args.model_input == "history":
        return common.make_windows(episodes, args.model_window)
    return common.make_windows(episodes, 1, inputs=[e[:, POSITION] for e in episodes])


def expert_data(args, cache):
    """Generated (or --demos) expert states, their cache key and their file."""
    if args.demos:
        states = common.load_demos(args.demos, "states", dim=12)
        steps = np.median([len(s) - 1 for s in states])
        print(f"{args.demos}: {len(states)} episodes, {demos_arrivals(states).mean():.1%} reach the target, "
              f"median {steps:.0f} steps (the figure's 'demonstrator' is ours)")
        return states, "file-" + runs.file_hash(args.demos), args.demos
    key = runs.config_hash("demos", args.n_demos, args.episode_len)
    path = runs.cached(cache / f"demos_{key}.npz", lambda: expert_demos(args))
    return common.load_demos(path, "states", dim=12), key, str(path)


def demos_arrivals(states):
    """Whether each episode ends touching the target: its last state within the two radii of it."""
    return np.array([np.linalg.norm(s[-1, 8:10]) * ARENA <= TARGET_R + AGENT_R + 1 for s in states])


def expert_demos(args):
    """The demonstrator's episodes, padded to the longest, with their lengths: a cache file."""
    (states, lengths), outcomes = generate_demos(args)
    print(f"demonstrator: {args.n_demos} episodes, {outcomes.mean():.1%} reach the target, "
          f"median {np.median(lengths) - 1:.0f} steps")
    return dict(states=states, lengths=lengths)


def train_models(args, cache, needed):
    """Step 1 of Algorithm 1 for the chosen curves, each model loaded from the cache where it is there.
    Returns {curve: what its runs read, as runs.Run's fields}: theta's (theta''s) file and sigma of
    the Gaussian, from held-out expert errors; the contrast curve's theta, theta_0 and sigma^2."""
    episodes, demo_key, demo_file = expert_data(args, cache)
    held_out = max(1, len(episodes) // 10)  # the last 10 % pick sigma and are not trained on
    train = episodes[:-held_out] or episodes
    test = episodes[-held_out:]
    inputs = {}
    names = needed & {"proposed", "proposed_pos"} | ({"proposed"} if "contrast" in needed else set())
    for name in sorted(names):
        key = runs.config_hash(name, demo_key, args.model_epochs, args.model_input, args.model_window)
        file = runs.cached(cache / f"{name}_{key}.pt", lambda: train_theta(args, train, name))
        inputs[name] = dict(model_file=file, sigma=held_out_sigma(args, load_model(file), test, name))
    if "contrast" in needed:
        inputs["contrast"] = train_reference(args, cache, inputs["proposed"]["model_file"], train, test)
    for name in ("gaifo", "bco"):  # the state-only peers (Beyond the paper) read the expert states in RL
        if name in needed:
            inputs[name] = dict(demo_file=demo_file)
    return inputs


def train_theta(args, episodes, name):
    """theta (proposed: the next state) or theta' (proposed_pos: the next position)."""
    common.seed_everything(0)
    x, y = model_windows(args, episodes)
    flat_in = np.concatenate(episodes)[:, list(range(12)) if args.model_input == "history" else POSITION]
    flat_out = np.concatenate(episodes)[:, OUTPUTS[name]]
    mean = flat_out.mean(0)
    std = flat_out.std(0) + 1e-6
    init = dict(in_dim=flat_in.shape[1], out_dim=len(OUTPUTS[name]), in_mean=flat_in.mean(0),
                in_std=flat_in.std(0) + 1e-6, mean=mean, std=std)
    model = InternalModel(**init)
    y = (y[:, OUTPUTS[name]] - mean) / std
    return common.fit_model(name, model, init, x, y.astype(np.float32), args.model_epochs)


def held_out_sigma(args, model, test, name):
    """sigma of (10), (11): the Gaussian reward exp(-e / 2 sigma^2) is 0.5 at the --sigma-quantile of the
    model's errors on held-out expert episodes."""
    x, y = model_windows(args, test)
    e = prediction_error(model, x, y[:, OUTPUTS[name]])
    sigma = float(np.sqrt(np.quantile(e, args.sigma_quantile) / (2 * np.log(2))))
    print(f"{name}: held-out expert error median {np.median(e):.3f}, sigma {sigma:.3f}")
    return sigma


def load_model(path, fast=False):
    """An internal model from its file (common.model_file); fast: for a reward's one window a step,
    ATen's LSTM kernel (runs.native_lstm_forward)."""
    return runs.native_lstm_forward(common.load_model(path, InternalModel), fast)


# ---------------------------------------------------------------------------
# Reward functions of the figure, r_t(s_t, a_t, s_{t+1}); the paper's equation numbers
# ---------------------------------------------------------------------------
def dense_reward(next_obs):
    """(9) r = -||p - p_tgt|| + ||p - p_obs||, p at t+1, in arena units."""
    return -float(np.linalg.norm(next_obs[8:10])) + float(np.linalg.norm(next_obs[10:12]))


class ShapedReward(gym.Wrapper):
    """Replaces the env's reward by (10) r = exp(-||s_{t+1} - theta(s_t)|| / 2 sigma1^2) or (11) the same with
    theta', the next position; keeps the agent's own recent states (the model's window). The contrast curve
    also reads theta_0 and sigma^2 (common.contrast_reward). The dense curve (9) keeps the env's reward."""

    def __init__(self, env, name, args, model=None, reference=None, sigma=1.0, sigma2=1.0):
        super().__init__(env)
        self.name = name
        self.args = args
        self.model = model
        self.sigma = sigma
        self.reference = reference
        self.sigma2 = sigma2

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.obs = obs
        self.history = deque([obs] * self.args.model_window, maxlen=self.args.model_window)
        return obs, info

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        if self.name == "contrast":  # ours: r = k(e) - k(e_0), k(e) = exp(-e^2 / 2 sigma^2)
            reward = float(common.contrast_reward(*self.error(self.obs, next_obs), self.sigma2))
        elif self.name == "gaifo":  # GAIfO: r = log D - log(1 - D) of the current D
            reward = float(self.model.reward(self.obs[None], next_obs[None])[0])
        elif self.name == "dense_bonus":  # a designer's: (9), + B at the target, - B at the obstacle
            reward += self.args.arrival_bonus * (info["success"] - info["collision"])
        elif self.name != "dense":  # (10), (11): r = exp(-e / 2 sigma^2)
            reward = float(common.gaussian_reward(self.error(self.obs, next_obs), self.sigma))
        self.obs = next_obs
        return next_obs, reward, terminated, truncated, info

    def branch(self):
        """A copy that steps on from this state and leaves it as it is (the reward maps); models shared."""
        other = copy.copy(self)
        other.env = copy.deepcopy(self.env)  # pymunk spaces copy; collisions do not change the reward
        other.history = self.history.copy()
        return other

    def error(self, obs, next_obs):
        """e = ||s_{t+1} - theta(s_t)|| (of the target the model predicts); (e, e_0) for the contrast."""
        window = (
            np.stack(self.history)[None] if self.args.model_input == "history" else obs[POSITION][None, None]
        )
        self.history.append(next_obs)
        if self.name == "contrast":  # theta and theta_0 both predict the next state
            models = (self.model, self.reference)
            return [float(prediction_error(m, window, next_obs[None])[0]) for m in models]
        return float(prediction_error(self.model, window, next_obs[OUTPUTS[self.name]][None])[0])


def make_env(args, run=None, learnt=None):
    """The arena; for a training run, with the run's reward r_t (ShapedReward, its model(s) loaded, or the
    reward `learnt` during the run: GAIfO's D) and the episode returns (RecordEpisodeStatistics)."""
    env = gym.make("InternalModelMover-v0", max_episode_steps=args.episode_len, render_mode="rgb_array")
    if run is None:
        return env
    model = learnt
    if model is None and run.model_file:
        model = load_model(run.model_file, args.job.fast)
    reference = load_model(run.reference_file, args.job.fast) if run.reference_file else None
    if learnt:  # DAC: a collision leads to the absorbing state, which D scores (Beyond the paper)
        env = common.AbsorbingState(env)
    env = ShapedReward(env, run.reward, args, model, reference, **run.constants())
    return gym.wrappers.RecordEpisodeStatistics(env)


# ---------------------------------------------------------------------------
# RL: DDPG (Lillicrap et al. 2016) with Ornstein-Uhlenbeck exploration
# ---------------------------------------------------------------------------
class Actor(nn.Module):
    """DDPG actor 64-64 ReLU (paper), tanh output."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
                                 nn.Linear(64, act_dim), nn.Tanh())

    def forward(self, x):
        return self.net(x)


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
                                 nn.Linear(64, 1))

    def forward(self, x, a):
        return self.net(torch.cat([x, a], 1))


class OUNoise:
    def __init__(self, size, theta, sigma, rng):
        self.size = size
        self.theta = theta
        self.sigma = sigma
        self.rng = rng
        self.reset()

    def reset(self):
        self.x = np.zeros(self.size)

    def __call__(self):
        self.x += -self.theta * self.x + self.sigma * self.rng.standard_normal(self.size)
        return self.x


class ReplayBuffer:
    def __init__(self, size, obs_dim, act_dim):
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.actions = np.zeros((size, act_dim), np.float32)
        self.rewards = np.zeros(size, np.float32)
        self.dones = np.zeros(size, np.float32)
        self.size = size
        self.pos = 0
        self.full = False
        self.writes = 0  # in all: a checkpoint saves the slots written since the one before

    def add(self, obs, next_obs, action, reward, done):
        i = self.pos
        self.writes += 1
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.dones[i] = done
        self.pos = (i + 1) % self.size
        self.full = self.full or i + 1 == self.size

    def sample(self, n, rng, device):
        idx = rng.integers(0, self.size if self.full else self.pos, n)
        return [torch.as_tensor(v[idx], device=device) for v in (self.obs, self.actions, self.rewards,
                                                                   self.next_obs, self.dones)]


METRICS = ["step", "score", "steps_to_target", "collisions", "train_return", "reward_mean", "critic_loss",
           "actor_loss", "q_mean", "sps"]  # metrics.csv's columns (sps: in timing.csv)


def train_run(args, run, learnt_reward=None):
    """Step 2 of Algorithm 1 for one (reward, seed) run: DDPG on the run's reward r_t (make_env), a greedy
    evaluation every eval_every steps. learnt_reward(args, run, device): for a reward that is learnt during
    the run (gaifo_for, Beyond the paper), that reward: the env pays it, each replayed batch is paid anew."""
    device = runs.pick_device(args.job.device)
    common.seed_everything(run.seed)
    rng = np.random.default_rng(run.seed)
    learnt = learnt_reward(args, run, device) if learnt_reward else None
    env = make_env(args, run, learnt)
    env.action_space.seed(run.seed)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    actor = Actor(obs_dim, act_dim).to(device)
    critic = Critic(obs_dim, act_dim).to(device)
    actor_target = Actor(obs_dim, act_dim).to(device)
    critic_target = Critic(obs_dim, act_dim).to(device)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    fused = True if args.job.fast else None  # one pass over each tensor a step; None: torch's default
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=fused)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, fused=fused)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim)
    noise = OUNoise(act_dim, args.ou_theta, args.ou_sigma, rng)
    # run plumbing: metrics.csv and the checkpoints a stopped run resumes from (a learnt reward's with them)
    log = runs.RunLog(run.out, METRICS, ["critic_loss", "actor_loss", "q_mean"], env, rb,
                      actor=actor, critic=critic, actor_opt=actor_opt, critic_opt=critic_opt,
                      actor_target=actor_target, critic_target=critic_target, rng=rng, learnt=learnt)

    obs, _ = env.reset(seed=run.seed)
    obs, start = log.resume(obs)  # a stopped run goes on from its last checkpoint
    for global_step in range(start, args.total_timesteps):
        if global_step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs, device=device)[None])[0].cpu().numpy()
            action = np.clip(action + noise(), -1, 1).astype(np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        rb.add(obs, next_obs, action, *replayed(args, reward, terminated, info))
        log.step(reward, info)
        obs = next_obs
        if terminated or truncated:
            obs, _ = log.env_reset(env)  # env.reset()
            noise.reset()

        if global_step >= args.learning_starts:
            b_obs, b_act, b_rew, b_next, b_done = rb.sample(args.batch_size, rng, device)
            if learnt:  # the batch paid by the current learnt reward, which then learns from the batch
                b_rew = learnt.relabel(b_obs, b_next, rng=rng)
            with torch.no_grad():
                next_q = critic_target(b_next, actor_target(b_next)).view(-1)
                target_q = b_rew + args.gamma * (1 - b_done) * next_q
            q = critic(b_obs, b_act).view(-1)
            critic_loss = F.mse_loss(q, target_q)
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()
            actor_loss = -critic(b_obs, actor(b_obs)).mean()
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            with torch.no_grad():
                for net, target in ((actor, actor_target), (critic, critic_target)):
                    for p, tp in zip(net.parameters(), target.parameters()):
                        tp.lerp_(p, args.tau)
            log.update(critic_loss, actor_loss, q.mean())

        if (global_step + 1) % args.eval_every == 0 or global_step + 1 == args.total_timesteps:
            score, steps, collisions = evaluate(actor, args, device)
            log.log(global_step + 1, score=score, steps_to_target=steps, collisions=collisions)
        log.save_if_due(global_step + 1)  # run plumbing: a checkpoint at the first episode start after a row
    if args.job.gif:
        save_gif(actor, args, device, Path(run.out) / "policy.gif")
    log.finish()


def replayed(args, reward, terminated, info):
    """(reward, done) of a step as the replay stores it. A truncation bootstraps and a collision ends the
    episode with nothing after it; the target's end is --target-end's: stay, the step's reward for ever
    after (r + gamma r + gamma^2 r + ... = r / (1 - gamma), as if the agent stayed there); bootstrap, the
    critic's value of the state reached; terminal, nothing after it (the paper's rewards pay a step near the
    target more than nothing, so the agent learns to hover beside it: docs/mover.md)."""
    if not (terminated and info["success"]) or args.target_end == "terminal":
        return reward, terminated
    if args.target_end == "stay":
        return reward / (1 - args.gamma), True
    return reward, False


EVAL_SEED = 10_000  # evaluation episodes use seeds 10000, 10001, ...: never a training seed


def evaluate(policy, args, device, episodes=None):
    """Greedy policy on fixed-seed episodes: success rate, mean steps (episode_len when the
    target is not reached) and collision rate. `policy` maps a batch of states to actions."""
    n = episodes or args.eval_episodes
    envs = [MoverEnv() for _ in range(n)]
    obs = np.stack([env.reset(seed=EVAL_SEED + i)[0] for i, env in enumerate(envs)])
    steps = np.full(n, args.episode_len)
    result = np.zeros((n, 2), bool)
    active = np.ones(n, bool)
    for t in range(args.episode_len):
        with torch.no_grad():
            actions = policy(torch.as_tensor(obs, device=device)).cpu().numpy()
        for i in np.flatnonzero(active):
            obs[i], _, done, _, info = envs[i].step(actions[i])
            if done:
                active[i] = False
                result[i] = (info["success"], info["collision"])
                steps[i] = t + 1 if info["success"] else args.episode_len
        if not active.any():
            break
    return float(result[:, 0].mean()), float(steps.mean()), float(result[:, 1].mean())


# ---------------------------------------------------------------------------
# The figure, and main
# ---------------------------------------------------------------------------
def demonstrator_level(args, straight=False):
    """Success rate of the human-like demonstrator (or of the straight line) on the evaluation seeds."""
    episodes = [demonstrate(MoverEnv(), EVAL_SEED + i, np.random.default_rng(i), args.episode_len, straight)
                for i in range(args.eval_episodes)]
    return float(np.mean([info["success"] for _, info in episodes]))


def train_curve(args, run):
    """One (reward, seed) run: BCO learns without RL (Beyond the paper); every other curve by train_run's
    DDPG, GAIfO's with its D."""
    if run.reward == "bco":
        return train_bco(args, run)
    return train_run(args, run, gaifo_for if run.reward == "gaifo" else None)


def main(args):
    if args.record_demos:
        return DemoRecorder(args.record_demos, args).run()
    exp_dir = runs.experiment_dir(args, "mover.py")  # this script's (script.txt): another's is refused
    run_inputs = {}  # curve -> the files and constants its runs read (runs.Run's fields); --plot-only: none
    if not args.job.plot_only:
        torch.set_num_threads(runs.cpus())
        run_inputs = train_models(args, Path(args.job.run_dir) / "cache" / "mover", set(args.rewards))
        analyse_rewards(args, run_inputs, exp_dir)
        if args.job.plot_reward:
            reward_maps(args, run_inputs, exp_dir)
            print(f"wrote {exp_dir / 'reward_maps.png'}")
            return
    planned = [] if args.job.plot_only else runs.plan_runs(exp_dir, args, run_inputs)
    if not runs.launch(args, planned, train_curve, args.exp_name):
        return  # submitted to SLURM: --plot-only draws the figure once the jobs have finished
    finished = plots.gather_runs(exp_dir, args.rewards, lambda curve: runs.settings(args, curve))
    if not finished:
        raise SystemExit(f"error: no finished runs under {exp_dir}")
    levels = {"demonstrator": demonstrator_level(args),
              "straight at the target": demonstrator_level(args, straight=True)}
    if args.demos:  # what the given demonstrations reach, beside our demonstrator's level
        levels["the --demos episodes"] = float(demos_arrivals(common.load_demos(args.demos, dim=12)).mean())
    text = plots.plot_and_summarise(
        exp_dir, finished, LABELS, levels, "success rate",
        "Mover with obstacle: performance of RL with each reward", lower_is_better=False, bounds=(0.0, 1.0),
        # against the designer's reward, paid at the target, where it ran; doing nothing never reaches
        # the target
        compare=("dense_bonus" if "dense_bonus" in finished else "dense", STATE_ONLY, 0.0),
        note=f"Score: fraction of {args.eval_episodes} greedy evaluation episodes (at most "
             f"{args.episode_len} steps) that reach the target, after {args.total_timesteps} training steps; "
             "metrics.csv also holds steps_to_target and collisions.")
    print(text)
    print(f"wrote {exp_dir / 'figure.png'} and {exp_dir / 'summary.md'}")


# ---------------------------------------------------------------------------
# Beyond the paper: the contrast curve's theta_0 (ours), the reward analysis and maps, the state-only
# peers GAIfO and BCO (Torabi, Warnell, Stone 2018), the policy's GIF
# ---------------------------------------------------------------------------
def train_reference(args, cache, theta_path, train, test):
    """theta_0 of the contrast curve (train_theta0), and sigma^2 from theta's errors on the held-out expert
    episodes (common.contrast_sigma2)."""
    n_transitions = sum(len(e) - 1 for e in train)
    key = runs.config_hash("contrast_theta0", n_transitions, args.episode_len, args.model_epochs,
                           args.model_input, args.model_window)
    theta = load_model(theta_path)
    path = runs.cached(cache / f"contrast_theta0_{key}.pt",
                       lambda: train_theta0(args, cache, n_transitions, theta))
    x, y = model_windows(args, test)
    sigma2 = common.contrast_sigma2(prediction_error(theta, x, y))
    print(f"contrast: sigma^2 = {sigma2:.4f} (median squared error of theta on {len(test)} held-out expert "
          "episodes)")
    return dict(model_file=theta_path, reference_file=path, sigma2=sigma2)


def train_theta0(args, cache, n_transitions, theta):
    """theta_0: theta's network, input, target (the next state), statistics and training, on uniformly
    random position commands, as many transitions as theta had (cached like the demos)."""
    random_key = runs.config_hash("random", n_transitions, args.episode_len)
    path = runs.cached(cache / f"random_states_{random_key}.npz",
                       lambda: random_play_file(args, n_transitions))
    episodes = common.load_demos(path, "states", dim=12)
    common.seed_everything(0)
    x, y = model_windows(args, episodes)
    init = dict(in_dim=theta.lstm.input_size, out_dim=12, in_mean=theta.in_mean, in_std=theta.in_std,
                mean=theta.mean, std=theta.std)
    model = InternalModel(**init)
    y = (y - theta.mean.numpy()) / theta.std.numpy()
    return common.fit_model("contrast theta_0", model, init, x, y.astype(np.float32), args.model_epochs)


def random_play_file(args, n_transitions, seed=54321):
    """Episodes of uniformly random position commands, at least n_transitions in all."""
    episodes = []
    while sum(len(e) - 1 for e in episodes) < n_transitions:
        episodes += random_play(args, 1, seed + len(episodes))
    return dict(states=common.pad_episodes(episodes), lengths=np.array([len(e) for e in episodes]))


def analyse_rewards(args, run_inputs, exp_dir, episodes=60, seed=30_000):
    """What each internal-model reward of this command pays on fresh episodes no model saw: the
    demonstrator's, uniformly random commands, and doing nothing (the command is the agent's own
    position). Writes reward_analysis.md; returns its rows' numbers."""
    expert = [demonstrate(MoverEnv(), seed + i, np.random.default_rng(seed + i), args.episode_len)[0]
              for i in range(episodes)]
    sets = [expert,
            random_play(args, episodes, seed + 1000),
            random_play(args, episodes, seed + 2000, still=True)]

    def errors(model, outputs):
        out = []
        for states in sets:
            x, y = model_windows(args, states)
            out.append(prediction_error(model, x, y[:, outputs]))
        return out

    rewards = {}
    for name in ("proposed", "proposed_pos"):
        if name in run_inputs and name in args.rewards:
            sigma = run_inputs[name]["sigma"]
            e = errors(load_model(run_inputs[name]["model_file"]), OUTPUTS[name])
            rewards[f"{LABELS[name]}: exp(-e / 2 sigma^2), sigma = {sigma:.3f}"] = [
                common.gaussian_reward(v, sigma) for v in e]
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        e = errors(load_model(contrast["model_file"]), OUTPUTS["proposed"])
        e0 = errors(load_model(contrast["reference_file"]), OUTPUTS["proposed"])
        rewards.update(common.contrast_analysis_rows(e, e0, contrast["sigma2"]))
    if not rewards:
        return {}
    setting = (f"Model input: {args.model_input}; {episodes} fresh episodes each of the demonstrator, "
               "uniformly random commands and doing nothing (the command is the agent's own position); "
               "reward per transition.")
    return common.write_reward_analysis(exp_dir, "Mover", setting, rewards, nothing="doing nothing")


def reward_maps(args, run_inputs, exp_dir, points=((0, 10), (1, 10), (2, 30)), seed=30_000, n=21):
    """What each reward pays for every position command of an n x n grid over the arena, in states of
    fresh demonstrator episodes (the analysis's first ones) given as (episode, step); the demonstrator's
    command marked: reward_maps.png. Returns {label: (maps (states, n, n), its commands (states, 2), their
    rewards (states,))}."""
    grid = np.linspace(-1, 1, n)
    actions = np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2).astype(np.float32)  # row: y, column: x
    envs = {"dense (9), the task's reward": ShapedReward(MoverEnv(), "dense", args)}
    for name in ("proposed", "proposed_pos"):
        if name in args.rewards:
            model = load_model(run_inputs[name]["model_file"], args.job.fast)
            sigma = run_inputs[name]["sigma"]
            env = ShapedReward(MoverEnv(), name, args, model, sigma=sigma)
            envs[f"{LABELS[name]}, sigma = {sigma:.3f}"] = env
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        theta, theta0 = (load_model(contrast[k], args.job.fast) for k in ("model_file", "reference_file"))
        envs["contrast, as trained: k(e) - k(e_0)"] = ShapedReward(
            MoverEnv(), "contrast", args, theta, reference=theta0, sigma2=contrast["sigma2"]
        )
    maps = {}
    for label, env in envs.items():
        rewards = np.zeros((len(points), n, n))
        experts = np.zeros((len(points), 2))
        expert_rewards = np.zeros(len(points))
        for i, (episode, step) in enumerate(points):
            env.reset(seed=seed + episode)
            demonstrator = HumanLikeDemonstrator(env.unwrapped, np.random.default_rng(seed + episode))
            for _ in range(step):
                env.step(demonstrator())
            experts[i] = demonstrator()
            rewards[i] = np.reshape([env.branch().step(a)[1] for a in actions], (n, n))
            expert_rewards[i] = env.branch().step(experts[i])[1]
        maps[label] = (rewards, experts, expert_rewards)
    titles = [f"episode {episode + 1}, step {step}" for episode, step in points]
    common.plot_reward_maps(Path(exp_dir) / "reward_maps.png", maps, grid, titles, "command x", "command y",
                            "Mover: the reward of every position command in states of fresh demonstrator "
                            "episodes")
    return maps


class Discriminator(nn.Module):
    """GAIfO's D(s_t, s_{t+1}): the logit of "an expert transition", from both states in expert-std units;
    two 100-unit tanh layers (DAC's)."""

    def __init__(self, mean, std):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(24, 100), nn.Tanh(), nn.Linear(100, 100), nn.Tanh(),
                                 nn.Linear(100, 1))
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, obs, next_obs):
        pair = torch.cat([(obs - self.mean) / self.std, (next_obs - self.mean) / self.std], -1)
        return self.net(pair)[..., 0]


def gaifo_for(args, run, device):
    """GAIfO's reward for train_run (common.GAIfO): this D and the expert's transitions (s_t, s_{t+1}), those
    into the absorbing state (common.with_absorbing) after each episode that ended at the target."""
    expert_states = common.load_demos(run.demo_file, "states", dim=12)
    obs = np.concatenate([s[:-1] for s in expert_states])
    next_obs = np.concatenate([s[1:] for s in expert_states])
    d = Discriminator(obs.mean(0), obs.std(0) + 1e-6).to(device)
    expert = (torch.as_tensor(obs, device=device), torch.as_tensor(next_obs, device=device))
    ends = [s[-1] for s in expert_states if len(s) - 1 < args.episode_len]  # at the target: DAC's absorbing
    expert = common.with_absorbing(expert, torch.as_tensor(np.array(ends), device=device).view(-1, 12),
                                   lambda s, s_next: (s, s_next))
    return common.GAIfO(d, expert, args.gaifo_gp)


class InverseModel(nn.Module):
    """BCO's M(s_t, s_{t+1}) -> a_t, the position command, learned from the agent's own transitions: the
    actor's network on both states in expert-std units. Where the agent runs at its top speed, the command
    shows only in its direction: M learns the mean command of such moves."""

    def __init__(self, mean, std):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.tile(mean, 2), dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(np.tile(std, 2), dtype=torch.float32))
        self.actor = Actor(24, 2)

    def forward(self, pair):  # pair: (N, 24), s_t and s_{t+1} side by side
        return self.actor((pair - self.mean) / self.std)


BCO_NOISE = 0.1  # std of the Gaussian noise on the cloned policy's commands in its own play


def train_bco(args, run):
    """BCO(alpha): eval_every steps of uniformly random commands, then at each evaluation M is fitted on all
    the agent's own transitions so far, labels the expert's transitions with commands, and the policy (the
    actor's network) is cloned from them and evaluated; the next eval_every steps are its own play. Both
    networks go on from their last fit, model_epochs epochs each. total_timesteps counts the steps played."""
    common.seed_everything(run.seed)
    rng = np.random.default_rng(run.seed)
    expert = common.load_demos(run.demo_file, "states", dim=12)
    expert_obs = np.concatenate([s[:-1] for s in expert])
    expert_pairs = np.concatenate([np.concatenate([s[:-1], s[1:]], 1) for s in expert])
    inverse = InverseModel(expert_obs.mean(0), expert_obs.std(0) + 1e-6)
    policy = Actor(12, 2)
    env = make_env(args)
    obs, _ = env.reset(seed=run.seed)
    pairs = []
    actions = []
    log = runs.MetricsLog(run.out, METRICS)
    for step in range(args.total_timesteps):
        if step < args.eval_every:  # before the first fit: uniformly random commands
            action = rng.uniform(-1, 1, 2).astype(np.float32)
        else:
            with torch.no_grad():
                action = policy(torch.as_tensor(obs)[None])[0].numpy()
            action = np.clip(action + BCO_NOISE * rng.standard_normal(2), -1, 1).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        pairs.append(np.concatenate([obs, next_obs]))
        actions.append(action)
        obs = env.reset()[0] if terminated or truncated else next_obs
        if (step + 1) % args.eval_every == 0 or step + 1 == args.total_timesteps:
            common.fit(inverse, np.stack(pairs), np.stack(actions), args.model_epochs, seed=step,
                       desc="BCO inverse model")
            with torch.no_grad():
                labels = inverse(torch.as_tensor(expert_pairs)).numpy()
            common.fit(policy, expert_obs, labels, args.model_epochs, seed=step, desc="BCO policy")
            score, steps, collisions = evaluate(policy, args, "cpu")
            log.log(step=step + 1, score=score, steps_to_target=steps, collisions=collisions)
            runs.report_progress((step + 1) % args.eval_every or args.eval_every)
    if args.job.gif:
        save_gif(policy, args, "cpu", Path(run.out) / "policy.gif")
    log.finish()


def save_gif(actor, args, device, path, episodes=3):
    """The greedy policy on the first evaluation episodes, one after another, its path drawn (10 steps/s)."""
    env = MoverEnv()
    frames = []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        path_so_far = [np.array(env.body.position)]
        frames.append(env.render(path=path_so_far))
        for _ in range(args.episode_len):
            with torch.no_grad():
                action = actor(torch.as_tensor(obs, device=device)[None])[0].cpu().numpy()
            obs, _, done, _, _ = env.step(action)
            path_so_far.append(np.array(env.body.position))
            frames.append(env.render(path=path_so_far))
            if done:
                break
    common.save_gif(path, frames, env.metadata["render_fps"])


if __name__ == "__main__":
    args = runs.cli(Args, PRESETS, __doc__)
    with runs.one_line_errors(args):  # a bad file, a full disk or Ctrl-C: one line, not a traceback
        main(args)
