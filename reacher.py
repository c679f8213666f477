"""Reacher: a 2-DoF arm learns to reach a target from an internal model of expert states (DDPG).

Kimura, Chaudhury, Tachibana, Dasgupta (2018), "Internal Model from Observations for
Reward Shaping", Section "Reacher" and its figure "Performance of RL for reacher".
`python reacher.py` trains every curve of that figure and writes
runs/reacher/figure.png and runs/reacher/summary.md; docs/reacher.md explains the curves.

How this file runs (its sections are in this order):
1. `main`: the expert's state-only demonstrations (`expert_data`);
2. `train_models`: Algorithm 1, step 1, theta and the figure's baseline models (cached);
3. `calibrated`: psi's constant c, from uniformly random actions;
4. `runs.plan_runs` and `runs.launch` -> `train_curve` for each (curve, seed) -> `train_run`: step 2,
   DDPG on the reward r_t of `ShapedReward` (the paper's equations (4)-(8));
5. the figure and its summary (`plots.gather_runs`, `plots.plot_and_summarise`).
"Beyond the paper", after `main`: the reward analysis and maps, the contrast's models,
GAIfO, BCO and the GIF.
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
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
import plots
import runs

Curve = Literal["dense", "sparse", "pm", "gm", "proposed", "contrast", "bc", "gaifo", "bco"]
CURVES = get_args(Curve)
LABELS = {
    "dense": "dense (4)",
    "sparse": "sparse (5)",
    "pm": "PM, state-action (6)",
    "gm": "GM, baseline (7)",
    "proposed": "proposed (8)",
    "contrast": "contrast: theta vs random-play theta_0",
    "bc": "behaviour cloning",
    "gaifo": "GAIfO, state-only peer",
    "bco": "BCO, state-only peer",
}
NEEDS_ACTIONS = {"pm", "bc"}  # the only curves that read the expert's actions
STATE_ONLY = ("proposed", "contrast", "gaifo", "bco")  # the methods that learn from expert states alone


# ---------------------------------------------------------------------------
# Args (docs/reacher.md, "Deviations", says why a default differs from the paper)
# ---------------------------------------------------------------------------
@dataclass
class Args:
    preset: runs.Preset = "default"
    """starting settings, which any other flag overrides: smoke (seconds: the tests' run), lab (minutes:
    README, "Presets"), default (the figure), paper (the paper's settings where this script deviates)"""
    exp_name: str = "reacher"
    """experiment name: outputs go to <run-dir>/<exp-name>/"""
    rewards: tuple[Curve | Literal["all"], ...] = ("all",)
    """curves to train, or all"""
    seeds: tuple[int, ...] = (1,)
    """seeds; each (reward, seed) is one independent run"""
    total_timesteps: int = 30000
    """environment steps per RL run (the paper does not state its budget)"""
    demos: str = ""
    """npz file of expert states ('states', (episodes, steps, 7)) to use instead of the generated ones"""
    # environment
    episode_len: int = 400
    """steps per episode (paper: 400)"""
    # expert demonstrations
    n_demos: int = 500
    """expert episodes to generate (paper: 2000)"""
    expert_gain: float = 0.3
    """proportional gain of the analytic expert (fraction of the joint error closed per step)"""
    # internal models
    model_input: Literal["position", "history"] = "position"
    """what theta reads: s_t without its joint velocities, or the last model-window full states (paper)"""
    model_window: int = 4
    """states the LSTM sees with --model-input history: s_{t-3..t} predicts s_{t+1}"""
    model_epochs: int = 5
    """training epochs of each internal model"""
    standardize: bool = True
    """measure ||s_{t+1} - theta(s_t)|| in units of the expert states' std (paper: raw units)"""
    # rewards
    action_cost: float = 0.01
    """weight w of r_env = -w ||a||_2 (paper: 1)"""
    calibrate: bool = True
    """model-based rewards use tanh(e / c), c = median error of random actions (paper: c = 1)"""
    # state-only peers
    gaifo_gp: float = 0.0
    """weight of the gradient penalty on GAIfO's discriminator (DAC: 10; here the largest that leaves D
    separating, benchmarks/gaifo_penalty.py)"""
    curve_options: ClassVar = {"gaifo": ("gaifo_gp",)}  # in GAIfO's config.json alone (runs.settings)
    # DDPG
    gamma: float = 0.5
    """discount factor (not stated in the paper)"""
    tau: float = 0.005
    """target network soft-update rate"""
    actor_lr: float = 1e-4
    """actor Adam learning rate (DDPG paper)"""
    critic_lr: float = 1e-3
    """critic Adam learning rate (DDPG paper)"""
    batch_size: int = 64
    """replay minibatch size (DDPG paper)"""
    buffer_size: int = 1_000_000
    """replay memory (paper: 1M steps)"""
    learning_starts: int = 1000
    """uniformly random actions before learning starts"""
    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion (DDPG paper)"""
    ou_sigma: float = 0.2
    """Ornstein-Uhlenbeck noise scale (DDPG paper)"""
    # evaluation
    eval_every: int = 2000
    """environment steps between greedy evaluations"""
    eval_episodes: int = 20
    """fixed-seed episodes per evaluation"""
    job: Annotated[runs.RunOptions, runs.RUN_FLAGS] = field(default_factory=runs.RunOptions)
    """how the runs are run (runs.RunOptions): the same flags in every script"""

    def __post_init__(self):
        runs.check_run_options(self, CURVES)
        at_least_1 = ("episode_len", "batch_size", "buffer_size", "eval_episodes", "n_demos", "model_window",
                      "model_epochs")
        runs.check_ranges(self, at_least_1, positive=("actor_lr", "critic_lr", "tau"),
                          at_least_0=("action_cost", "ou_theta", "ou_sigma"))
        if self.tau > 1:
            raise ValueError("--tau must be at most 1 (the fraction of the way to the network each update)")
        if not 0 < self.expert_gain <= 1:
            raise ValueError("--expert-gain must be in (0, 1]: the fraction of the joint error closed a step")


# --preset: named starting points (README, "Presets"); a flag given on the command line overrides them.
PRESETS = {
    "smoke": dict(total_timesteps=200, learning_starts=150, eval_every=100, eval_episodes=1, episode_len=60,
                  n_demos=20, model_epochs=1),
    "lab": dict(rewards=("dense", "sparse", "proposed"), total_timesteps=10_000, n_demos=200),
    "default": {},
    # the paper's gamma, model input and tanh(e); errors stay in expert-std units and w = 0.01, without which
    # dense stands still (docs/reacher.md, "The paper's settings")
    "paper": dict(gamma=0.99, model_input="history", calibrate=False),
}


# ---------------------------------------------------------------------------
# Environment: 2-DoF planar arm, links 0.1 and 0.11, theta_dot = 0.05 a
# ---------------------------------------------------------------------------
L1 = 0.1
L2 = 0.11
SPEED = 0.05  # theta_dot = 0.05 a (paper)
JOINTS = 2  # an action: the two joints' commanded speeds
POSITION = [0, 1, 2, 5, 6]  # s without the joint velocities: p2, theta2, target
TARGET_RANGE = 0.27  # target x, y ~ U[-0.27, 0.27] (paper)


def forward_kinematics(theta1, theta2):
    """End of the first link p2 and end-effector p_ee."""
    p2 = np.array([L1 * np.cos(theta1), L1 * np.sin(theta1)])
    return p2, p2 + L2 * np.array([np.cos(theta1 + theta2), np.sin(theta1 + theta2)])


class ReacherEnv(gym.Env):
    """State s = (p2 x, p2 y, theta2, theta1_dot, theta2_dot, target x, target y).

    The arm is kinematic, as the paper's control law is: theta_dot = 0.05 a exactly, a
    clipped to [-1, 1], theta2 stopped at the joint limits [-pi, pi]. A physics engine
    (pymunk motors) would only approximate this law with solver error and add nothing.
    Targets out of the arm's reach (|p| > 0.21 or < 0.01, about 45 % of the square)
    are redrawn, so that every episode can be solved.
    The env's own reward is -||p_ee - p_tgt||; training replaces it by the curve's reward.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode=None):
        high = np.array([L1, L1, np.pi, SPEED, SPEED, TARGET_RANGE, TARGET_RANGE], dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (JOINTS,), dtype=np.float32)
        self.render_mode = render_mode

    def _obs(self):
        p2, _ = forward_kinematics(self.theta1, self.theta2)
        return np.array([*p2, self.theta2, *self.theta_dot, *self.target], dtype=np.float32)

    def distance(self):
        return float(np.linalg.norm(forward_kinematics(self.theta1, self.theta2)[1] - self.target))

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.theta1, self.theta2 = self.np_random.uniform(-np.pi, np.pi, size=2)
        self.theta_dot = np.zeros(2)
        while True:
            self.target = self.np_random.uniform(-TARGET_RANGE, TARGET_RANGE, size=2)
            if abs(L2 - L1) < np.linalg.norm(self.target) < L1 + L2:
                break
        return self._obs(), {"distance": self.distance()}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        theta2 = np.clip(self.theta2 + SPEED * action[1], -np.pi, np.pi)
        self.theta_dot = np.array([SPEED * action[0], theta2 - self.theta2])
        self.theta1 = float(
            np.arctan2(np.sin(self.theta1 + self.theta_dot[0]), np.cos(self.theta1 + self.theta_dot[0]))
        )
        self.theta2 = float(theta2)
        d = self.distance()
        return self._obs(), -d, False, False, {"distance": d}

    def render(self, size=200):
        """Links blue, end-effector green, target red (as the paper's figure)."""
        img = np.full((size, size, 3), 255, dtype=np.uint8)
        scale = size / (2 * TARGET_RANGE)
        ys, xs = np.mgrid[0:size, 0:size]
        world = np.stack([(xs + 0.5) / scale - TARGET_RANGE, TARGET_RANGE - (ys + 0.5) / scale], -1)
        p2, pee = forward_kinematics(self.theta1, self.theta2)
        for a, b in ((np.zeros(2), p2), (p2, pee)):
            t = np.clip(((world - a) @ (b - a)) / max((b - a) @ (b - a), 1e-12), 0, 1)
            img[np.linalg.norm(world - (a + t[..., None] * (b - a)), axis=-1) < 0.008] = (40, 90, 200)
        for point, color in ((self.target, (220, 30, 30)), (pee, (30, 170, 60))):
            img[np.linalg.norm(world - point, axis=-1) < 0.012] = color
        return img


gym.register("InternalModelReacher-v0", entry_point=ReacherEnv, max_episode_steps=400)


# ---------------------------------------------------------------------------
# Expert demonstrations: inverse kinematics + proportional joint control
# ---------------------------------------------------------------------------
def expert_action(env, gain):
    """Drive the joints towards the nearer inverse-kinematics solution for the target."""
    x, y = env.target
    cos2 = np.clip((x * x + y * y - L1 * L1 - L2 * L2) / (2 * L1 * L2), -1.0, 1.0)
    best = None
    for theta2 in (np.arccos(cos2), -np.arccos(cos2)):
        theta1 = np.arctan2(y, x) - np.arctan2(L2 * np.sin(theta2), L1 + L2 * np.cos(theta2))
        err = np.array([np.angle(np.exp(1j * (theta1 - env.theta1))), theta2 - env.theta2])
        if best is None or np.abs(err).sum() < np.abs(best).sum():
            best = err
    return np.clip(gain * best / SPEED, -1.0, 1.0).astype(np.float32)


def generate_demos(args, seed=12345, episodes=None):
    """Expert episodes: states (E, T+1, 7) and, stored apart, actions (E, T, 2)."""
    env = ReacherEnv()
    episodes = episodes or args.n_demos
    states = np.zeros((episodes, args.episode_len + 1, 7), np.float32)
    actions = np.zeros((episodes, args.episode_len, 2), np.float32)
    final = []
    for i in range(episodes):
        states[i, 0], _ = env.reset(seed=seed + i)
        for t in range(args.episode_len):
            actions[i, t] = expert_action(env, args.expert_gain)
            states[i, t + 1], *_ = env.step(actions[i, t])
        final.append(env.distance())
    return states, actions, np.array(final)


def random_play(args, episodes, seed, still=False):
    """Episodes of uniformly random actions (theta_0's data: no expert), or of doing nothing
    (a = 0, `still`); states only (E, T+1, 7)."""
    env = ReacherEnv()
    rng = np.random.default_rng(seed)
    states = np.zeros((episodes, args.episode_len + 1, 7), np.float32)
    for i in range(episodes):
        states[i, 0], _ = env.reset(seed=seed + i)
        for t in range(args.episode_len):
            action = np.zeros(2) if still else rng.uniform(-1, 1, 2)
            states[i, t + 1], *_ = env.step(action)
    return states


def expert_data(args, cache):
    """Generated (or --demos) expert states, the actions where there are any, the data's key and its file."""
    if args.demos:
        states = common.load_demos(args.demos, "states", dim=7)  # raises first on a file it cannot read
        has_actions = "actions" in common.npz_names(args.demos)
        actions = common.load_demos(args.demos, "actions", dim=2) if has_actions else None
        final = demos_final_distances(states)
        print(f"{args.demos}: {len(states)} episodes, final distance median {np.median(final):.4f}, "
              f"{(final < 0.01).mean():.1%} within 0.01 (the figure's 'expert' is the analytic expert)")
        return states, actions, "file-" + runs.file_hash(args.demos), args.demos
    key = runs.config_hash("demos", args.n_demos, args.episode_len, args.expert_gain)
    path = runs.cached(cache / f"expert_{key}.npz", lambda: expert_demos(args))
    return common.load_demos(path, "states", dim=7), common.load_demos(path, "actions", dim=2), key, str(path)


def demos_final_distances(states):
    """Each episode's distance from the end-effector to the target at its last state (from p2 and theta2)."""
    last = np.array([episode[-1] for episode in states])
    theta1 = np.arctan2(last[:, 1], last[:, 0])
    _, p_ee = forward_kinematics(theta1, last[:, 2])
    return np.linalg.norm(p_ee.T - last[:, 5:7], axis=1)


def expert_demos(args):
    """The analytic expert's episodes (states, and the actions that only PM and BC read): a cache file."""
    states, actions, final = generate_demos(args)
    print(f"expert: {args.n_demos} episodes, final distance median {np.median(final):.4f}, "
          f"{(final < 0.01).mean():.1%} within 0.01")
    return dict(states=states, actions=actions)


# ---------------------------------------------------------------------------
# Internal models: proposed theta (LSTM), PM theta_{+a}, GM theta_g, and BC
# ---------------------------------------------------------------------------
class InternalModel(nn.Module):
    """theta: two 128-unit LSTM layers (tanh) and a 40-unit ReLU layer (paper).

    Reads a window of standardised inputs and predicts s_{t+1} in standardised units;
    `mean`/`std` are the expert states' statistics, saved with the weights."""

    def __init__(self, in_dim, out_dim, in_mean, in_std, mean, std):
        super().__init__()
        self.lstm = nn.LSTM(in_dim, 128, num_layers=2, batch_first=True)
        self.head = nn.Sequential(nn.Linear(128, 40), nn.ReLU(), nn.Linear(40, out_dim))
        for name, value in (("in_mean", in_mean), ("in_std", in_std), ("mean", mean), ("std", std)):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))

    def forward(self, x):
        return self.head(self.lstm((x - self.in_mean) / self.in_std)[0][:, -1])


class GenerativeModel(nn.Module):
    """theta_g: reconstructs a state through a 2-unit code; no temporal order (GM baseline)."""

    def __init__(self, dim, mean, std):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, 64), nn.ReLU(), nn.Linear(64, 2), nn.Linear(2, 64), nn.ReLU(),
                                 nn.Linear(64, dim))
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, x):  # x: (N, 1, dim), the window of make_windows(window=1)
        return self.net((x[:, -1] - self.mean) / self.std)


def prediction_error(model, x, next_state, standardize):
    """e = ||s_{t+1} - theta(x)||, in expert-std units or in raw state units."""
    with torch.no_grad():
        pred = model(torch.as_tensor(x))
        target = torch.as_tensor(next_state)
        if standardize:
            return torch.linalg.norm((target - model.mean) / model.std - pred, dim=-1).numpy()
        return torch.linalg.norm(target - (pred * model.std + model.mean), dim=-1).numpy()


class BCPolicy(nn.Module):
    """Behaviour cloning: the actor network trained on expert state-action pairs, reading
    the same state features as theta (--model-input: with the velocities it learns to
    continue its current motion, as theta does, and wanders off)."""

    def __init__(self, features):
        super().__init__()
        self.register_buffer("features", torch.as_tensor(features, dtype=torch.long))
        self.actor = Actor(len(features), JOINTS)

    def forward(self, x):
        return self.actor(x[..., self.features])


def train_models(args, cache, needed):
    """Step 1 of Algorithm 1 for the chosen curves, each model loaded from the cache where it is there.
    Returns {curve, or ("bc", seed): the files and constants its runs read, as runs.Run's fields}."""
    states, actions, demo_key, demo_file = expert_data(args, cache)
    if actions is not None and [len(a) for a in actions] != [len(s) - 1 for s in states]:
        raise common.DemoError("expert actions do not match the states (need one action per transition)")
    if needed & NEEDS_ACTIONS and actions is None:
        raise common.DemoError(
            f"{args.demos}: no 'actions' array; curves {sorted(needed & NEEDS_ACTIONS)} need them"
        )
    flat = np.concatenate(states)
    mean = flat.mean(0)
    std = flat.std(0) + 1e-6

    def path(name, *settings):  # a model's file: its name carries what it was trained on and with
        return cache / f"{name}_{runs.config_hash(name, demo_key, args.model_epochs, *settings)}.pt"

    inputs = {}
    if "proposed" in needed:
        theta = runs.cached(path("proposed", args.model_input, args.model_window),
                            lambda: train_theta(args, states, mean, std))
        inputs["proposed"] = dict(model_file=theta)
    if "pm" in needed:
        pm = runs.cached(path("pm", args.model_window), lambda: train_pm(args, states, actions, mean, std))
        inputs["pm"] = dict(model_file=pm)
    if "gm" in needed:
        inputs["gm"] = dict(model_file=runs.cached(path("gm"), lambda: train_gm(args, states, mean, std)))
    for seed in args.seeds if "bc" in needed else ():  # one BC policy per seed
        bc = runs.cached(path("bc", args.model_input, seed), lambda: train_bc(args, states, actions, seed))
        inputs["bc", seed] = dict(model_file=bc)
    if "contrast" in needed:  # ours (Beyond the paper): theta and theta_0
        inputs["contrast"] = train_reference(args, cache, states, demo_key, mean, std)
    for name in ("gaifo", "bco"):  # the state-only peers (Beyond the paper) read the expert states in RL
        if name in needed:
            inputs[name] = dict(demo_file=demo_file)
    return inputs


def train_theta(args, episodes, mean, std, name="proposed"):
    """theta (and the contrast curve's theta_0): reads s_{t-3..t} (--model-input history) or s_t without
    its joint velocities (position); predicts s_{t+1} in expert-std units."""
    common.seed_everything(0)
    features = list(range(7)) if args.model_input == "history" else POSITION
    init = dict(in_dim=len(features), out_dim=7, in_mean=mean[features], in_std=std[features], mean=mean,
                std=std)
    model = InternalModel(**init)
    x, y = model_windows(args, episodes)
    return common.fit_model(name, model, init, x, ((y - mean) / std).astype(np.float32), args.model_epochs)


def train_pm(args, states, actions, mean, std):
    """theta_{+a}, the state-action model of (6): (s, a)_{t-3..t} -> s_{t+1}."""
    sa = [np.concatenate([s[:-1], a], 1) for s, a in zip(states, actions)]
    flat = np.concatenate(sa)
    common.seed_everything(0)
    init = dict(in_dim=9, out_dim=7, in_mean=flat.mean(0), in_std=flat.std(0) + 1e-6, mean=mean, std=std)
    model = InternalModel(**init)
    x, y = common.make_windows(states, args.model_window, inputs=[np.vstack([v, v[-1:]]) for v in sa])
    return common.fit_model("pm", model, init, x, ((y - mean) / std).astype(np.float32), args.model_epochs)


def train_gm(args, states, mean, std):
    """theta_g, the generative baseline of (7): s_{t+1} -> s_{t+1}."""
    common.seed_everything(0)
    init = dict(dim=7, mean=mean, std=std)
    model = GenerativeModel(**init)
    x = common.make_windows([s[1:] for s in states], 1)[0]
    y = (x[:, -1] - mean) / std
    return common.fit_model("gm", model, init, x, y.astype(np.float32), args.model_epochs)


def train_bc(args, states, actions, seed):
    """Behaviour cloning: the actor's network trained on the expert's (state, action) pairs."""
    common.seed_everything(seed)
    init = dict(features=POSITION if args.model_input == "position" else list(range(7)))
    model = BCPolicy(**init)
    x = np.concatenate([s[:-1] for s in states])
    y = np.concatenate(actions)
    return common.fit_model("bc", model, init, x, y.astype(np.float32), args.model_epochs, seed=seed)


def model_windows(args, episodes):
    """(inputs, s_{t+1}) of every transition, as theta reads them (--model-input)."""
    if args.model_input == "history":
        return common.make_windows(episodes, args.model_window)
    return common.make_windows(episodes, 1, inputs=[s[:, POSITION] for s in episodes])


MODELS = {"proposed": InternalModel, "contrast": InternalModel, "pm": InternalModel, "gm": GenerativeModel,
          "bc": BCPolicy}  # each curve's model class


def load_model(name, path, fast=False):
    """Curve `name`'s model from its file (common.model_file). fast: for a reward's one window a step,
    ATen's LSTM kernel (runs.native_lstm_forward)."""
    return runs.native_lstm_forward(common.load_model(path, MODELS[name]), fast)


# ---------------------------------------------------------------------------
# Reward functions of the figure, r_t(s_t, a_t, s_{t+1}), as a gymnasium wrapper; the paper's equation numbers
# ---------------------------------------------------------------------------
def tanh_reward(e, k=1.0, c=1.0):
    """psi tanh, the paper's (5)-(8): r = -k tanh(e / c) (paper: c = 1)."""
    return -k * np.tanh(e / c)


class ShapedReward(gym.Wrapper):
    """Replaces the env's reward by one curve's r_t; keeps the agent's own recent states (the model's window).

    `c` divides the model error inside tanh (paper: c = 1; --calibrate: the median error of uniformly random
    actions: docs/reacher.md, "Deviations"). The contrast curve also reads theta_0 and sigma^2.
    info["model_error"]: e.
    """

    def __init__(self, env, name, args, model=None, reference=None, c=1.0, sigma2=1.0):
        super().__init__(env)
        self.name = name
        self.args = args
        self.model = model
        self.c = c
        self.reference = reference
        self.sigma2 = sigma2

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.obs = obs
        self.history = deque([obs] * self.args.model_window, maxlen=self.args.model_window)
        self.sa_history = None  # padded with (s_0, a_0) at the first step, as in training
        return obs, info

    def step(self, action):
        next_obs, _, terminated, truncated, info = self.env.step(action)
        r_env = -self.args.action_cost * float(np.linalg.norm(action))  # r_env = -w ||a_t||_2
        if self.name == "dense":  # (4) r = -||p_ee - p_tgt|| + r_env
            reward = -info["distance"] + r_env
        elif self.name == "sparse":  # (5) r = -100 tanh(||p_ee - p_tgt||) + r_env
            reward = float(tanh_reward(info["distance"], 100.0)) + r_env
        elif self.name == "gaifo":  # GAIfO: r = log D - log(1 - D) of the current D + r_env
            reward = float(self.model.reward(self.obs[None], next_obs[None])[0]) + r_env
        else:
            e = self.error(self.obs, action, next_obs)
            info["model_error"] = e
            if self.name == "contrast":  # ours: r = k(e) - k(e_0), k(e) = exp(-e^2 / 2 sigma^2), + r_env
                reward = float(common.contrast_reward(*e, self.sigma2)) + r_env
            elif self.name == "gm":  # (7) r = -tanh(||s_{t+1} - theta_g(s_{t+1})||) + r_env
                reward = float(tanh_reward(e, 1.0, self.c)) + r_env
            else:  # (6) pm and (8) proposed: r = -10 tanh(||s_{t+1} - theta(s_t)||) + r_env
                reward = float(tanh_reward(e, 10.0, self.c)) + r_env
        self.obs = next_obs
        return next_obs, reward, terminated, truncated, info

    def branch(self):
        """A copy that steps on from this state and leaves it as it is (the reward maps); models shared."""
        other = copy.copy(self)
        other.env = copy.deepcopy(self.env)
        other.history = self.history.copy()
        other.sa_history = None if self.sa_history is None else self.sa_history.copy()
        return other

    def error(self, obs, action, next_obs):
        """e = ||s_{t+1} - model(...)|| for the model-based curves; (e, e_0) for the contrast curve."""
        window = np.stack(self.history)[None]
        self.history.append(next_obs)
        if self.name == "pm":  # theta_{+a} reads state-action pairs
            pair = np.concatenate([obs, action]).astype(np.float32)
            if self.sa_history is None:
                self.sa_history = deque([pair] * self.args.model_window, maxlen=self.args.model_window)
            self.sa_history.append(pair)
            window = np.stack(self.sa_history)[None]
        elif self.name == "gm":  # theta_g reconstructs s_{t+1} from s_{t+1}
            window = next_obs[None, None]
        elif self.args.model_input == "position":
            window = obs[POSITION][None, None]
        e = float(prediction_error(self.model, window, next_obs[None], self.args.standardize)[0])
        if self.reference is None:
            return e
        e0 = float(prediction_error(self.reference, window, next_obs[None], self.args.standardize)[0])
        return e, e0


def make_env(args, run=None, learnt=None):
    """The arm; for a training run, with the run's reward r_t in place of the env's (ShapedReward, its
    model(s) loaded, or the reward `learnt` during the run: GAIfO's D) and the episode returns in
    info["episode"] (RecordEpisodeStatistics)."""
    env = gym.make("InternalModelReacher-v0", max_episode_steps=args.episode_len, render_mode="rgb_array")
    if run is None:
        return env
    model = learnt
    if model is None and run.model_file:
        model = load_model(run.reward, run.model_file, args.job.fast)
    reference = load_model(run.reward, run.reference_file, args.job.fast) if run.reference_file else None
    env = ShapedReward(env, run.reward, args, model, reference, **run.constants())
    return gym.wrappers.RecordEpisodeStatistics(env)


def calibrate(name, model, args, episodes=10, seed=20_000):
    """Median model error of uniformly random actions (the c of ShapedReward)."""
    rng = np.random.default_rng(seed)
    env = ShapedReward(ReacherEnv(), name, args, model)
    errors = []
    for i in range(episodes):
        env.reset(seed=seed + i)
        for _ in range(args.episode_len):
            *_, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            errors.append(info["model_error"])
    return float(np.median(errors))


def calibrated(args, run_inputs):
    """run_inputs (train_models) with c of tanh for the model-based curves (--calibrate): the median error of
    uniformly random actions."""
    for name in ("pm", "gm", "proposed"):
        if name in run_inputs and args.calibrate:
            model = load_model(name, run_inputs[name]["model_file"], args.job.fast)
            run_inputs[name]["c"] = calibrate(name, model, args)
    return run_inputs


# ---------------------------------------------------------------------------
# RL: DDPG (Lillicrap et al. 2016) with Ornstein-Uhlenbeck exploration
# ---------------------------------------------------------------------------
class Actor(nn.Module):
    """DDPG actor 400-300 ReLU, tanh output (paper); also the BC policy."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, 400), nn.ReLU(), nn.Linear(400, 300), nn.ReLU(),
                                 nn.Linear(300, act_dim), nn.Tanh())

    def forward(self, x):
        return self.net(x)


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, 400), nn.ReLU(), nn.Linear(400, 300), nn.ReLU(),
                                 nn.Linear(300, 1))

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


METRICS = ["step", "score", "dense_return", "train_return", "reward_mean", "critic_loss", "actor_loss",
           "q_mean", "sps"]  # metrics.csv's columns (sps: in timing.csv)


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
        # truncation bootstraps: only terminations are "done"
        rb.add(obs, next_obs, action, reward, terminated)
        log.step(reward, info)
        obs = next_obs
        if terminated or truncated:
            obs, _ = log.env_reset(env)  # env.reset()
            noise.reset()

        if global_step >= args.learning_starts:
            b_obs, b_act, b_rew, b_next, b_done = rb.sample(args.batch_size, rng, device)
            if learnt:  # the batch paid by the current learnt reward, + r_env; it then learns from the batch
                b_rew = learnt.relabel(b_obs, b_next, rng=rng) - args.action_cost * b_act.norm(dim=1)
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
            score, dense_return = evaluate(actor, args, device)
            log.log(global_step + 1, score=score, dense_return=dense_return)
        log.save_if_due(global_step + 1)  # run plumbing: a checkpoint at the first episode start after a row
    if args.job.gif:
        save_gif(actor, args, device, Path(run.out) / "policy.gif")
    log.finish()


EVAL_SEED = 10_000  # evaluation episodes use seeds 10000, 10001, ...: never a training seed


def evaluate(actor, args, device):
    """Greedy policy on fixed-seed episodes: mean final distance and mean dense return."""
    envs = [ReacherEnv() for _ in range(args.eval_episodes)]
    obs = np.stack([env.reset(seed=EVAL_SEED + i)[0] for i, env in enumerate(envs)])
    dense_return = np.zeros(len(envs))
    for _ in range(args.episode_len):
        with torch.no_grad():
            actions = actor(torch.as_tensor(obs, device=device)).cpu().numpy()
        for i, env in enumerate(envs):
            obs[i], r, *_ = env.step(actions[i])
            dense_return[i] += r - args.action_cost * np.linalg.norm(actions[i])
    return float(np.mean([env.distance() for env in envs])), float(dense_return.mean())


# ---------------------------------------------------------------------------
# The figure, and main
# ---------------------------------------------------------------------------
def reference_levels(args):
    """Scores of the analytic expert and of doing nothing, on the evaluation seeds."""
    levels = {}
    for label, act in (("expert", lambda env: expert_action(env, args.expert_gain)),
                       ("no action", lambda env: np.zeros(2))):
        envs = [ReacherEnv() for _ in range(args.eval_episodes)]
        for i, env in enumerate(envs):
            env.reset(seed=EVAL_SEED + i)
            for _ in range(args.episode_len):
                env.step(act(env))
        levels[label] = float(np.mean([env.distance() for env in envs]))
    if args.demos:  # what the given demonstrations reach, beside the analytic expert's level
        final = demos_final_distances(common.load_demos(args.demos, dim=7))
        levels["the --demos episodes"] = float(final.mean())
    return levels


def train_curve(args, run):
    """One (reward, seed) run of the figure: behaviour cloning and BCO learn without RL; every other curve
    is train_run's DDPG, GAIfO's with its discriminator learnt alongside (both peers: Beyond the paper)."""
    if run.reward == "bc":  # behaviour cloning needs no RL: its greedy policy is evaluated once
        policy = load_model("bc", run.model_file)
        score, dense_return = evaluate(policy, args, runs.pick_device(args.job.device))
        return runs.log_once(run.out, METRICS, step=0, score=score, dense_return=dense_return)
    if run.reward == "bco":
        return train_bco(args, run)
    return train_run(args, run, gaifo_for if run.reward == "gaifo" else None)


def main(args):
    exp_dir = runs.experiment_dir(args, "reacher.py")  # this script's (script.txt): another's is refused
    run_inputs = {}  # curve -> the files and constants its runs read (runs.Run's fields); --plot-only: none
    if not args.job.plot_only:
        # one thread: the small LSTMs fit as fast as on two idle, far faster beside other work, and to the
        # same bytes (benchmarks/README.md, "Threads")
        torch.set_num_threads(1)
        run_inputs = train_models(args, Path(args.job.run_dir) / "cache" / "reacher", set(args.rewards))
        run_inputs = calibrated(args, run_inputs)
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
    levels = reference_levels(args)
    text = plots.plot_and_summarise(
        exp_dir, finished, LABELS, levels, "final distance to target",
        "Reacher: performance of RL with each reward", lower_is_better=True, bounds=(0.0, np.inf),
        compare=("dense", STATE_ONLY, levels["no action"]),
        note=f"Score: mean final end-effector distance to the target over {args.eval_episodes} greedy "
             f"evaluation episodes of {args.episode_len} steps, after {args.total_timesteps} training steps.")
    print(text)
    print(f"wrote {exp_dir / 'figure.png'} and {exp_dir / 'summary.md'}")


# ---------------------------------------------------------------------------
# Beyond the paper: the contrast curve's models (ours), the reward analysis and maps, the state-only
# peers GAIfO and BCO (Torabi, Warnell, Stone 2018), the policy's GIF
# ---------------------------------------------------------------------------
def train_reference(args, cache, states, demo_key, mean, std):
    """The contrast curve's theta (90 % of the expert episodes) and theta_0 (as many episodes of
    uniformly random actions, no expert): the same input, target, network and training.
    sigma^2 comes from theta's errors on the held-out 10 % (common.contrast_sigma2)."""
    held_out = max(1, len(states) // 10)
    train = states[:-held_out] or states
    test = states[-held_out:]
    random_key = runs.config_hash("random", len(train), args.episode_len)
    random_path = runs.cached(cache / f"random_states_{random_key}.npz",
                              lambda: dict(states=random_play(args, len(train), seed=54321)))
    random_episodes = common.load_demos(random_path, "states", dim=7)
    files = []
    for name, episodes, data_key in (("theta", train, demo_key), ("theta0", random_episodes, random_key)):
        key = runs.config_hash(f"contrast_{name}", data_key, args.model_input, args.model_window,
                               args.model_epochs)
        file = cache / f"contrast_{name}_{key}.pt"
        files.append(runs.cached(file, lambda: train_theta(args, episodes, mean, std, f"contrast {name}")))
    x, y = model_windows(args, test)
    theta = load_model("contrast", files[0])
    sigma2 = common.contrast_sigma2(prediction_error(theta, x, y, args.standardize))
    print(f"contrast: sigma^2 = {sigma2:.4f} (median squared error of theta on {len(test)} held-out expert "
          "episodes)")
    return dict(model_file=files[0], reference_file=files[1], sigma2=sigma2)


def analyse_rewards(args, run_inputs, exp_dir, episodes=20, seed=30_000):
    """What each internal-model reward of this command pays on fresh episodes that no model saw:
    the analytic expert, uniformly random actions, and doing nothing (a = 0). Model terms only
    (r_env is the same for every curve). Writes reward_analysis.md; returns its rows' numbers."""
    sets = {"expert": generate_demos(args, seed=seed, episodes=episodes)[0],
            "random": random_play(args, episodes, seed + 1000),
            "still": random_play(args, episodes, seed + 2000, still=True)}

    def errors(model):
        out = []
        for states in sets.values():
            x, y = model_windows(args, list(states))
            out.append(prediction_error(model, x, y, args.standardize))
        return out

    rewards = {}
    if "proposed" in run_inputs:
        c = run_inputs["proposed"].get("c", 1.0)
        e = errors(load_model("proposed", run_inputs["proposed"]["model_file"]))
        rewards[f"proposed (8), as trained: -10 tanh(e / c), c = {c:.3f}"] = [-10 * np.tanh(v / c) for v in e]
        if args.calibrate:
            rewards["proposed (8), paper's psi: -10 tanh(e)"] = [-10 * np.tanh(v) for v in e]
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        e = errors(load_model("contrast", contrast["model_file"]))
        e0 = errors(load_model("contrast", contrast["reference_file"]))
        rewards.update(common.contrast_analysis_rows(e, e0, contrast["sigma2"]))
    if not rewards:
        return {}
    setting = (f"Model input: {args.model_input}; {episodes} fresh episodes of {args.episode_len} steps "
               "each of the analytic expert, uniformly random actions and doing nothing (a = 0); reward per "
               "transition, model term only (r_env left out).")
    return common.write_reward_analysis(exp_dir, "Reacher", setting, rewards, nothing="doing nothing")


def reward_maps(args, run_inputs, exp_dir, points=((0, 15), (1, 15), (0, 200)), seed=30_000, n=21):
    """What each reward pays for every action a of an n x n grid over [-1, 1]^2, in the states of fresh
    expert episodes (the analysis's first ones) given as (episode, step): moving to the target, and resting
    on it; the expert's action marked: reward_maps.png. Model terms only, as in the analysis (the dense
    reward for comparison). Returns {label: (maps (states, n, n), the expert's actions (states, 2), their
    rewards (states,))}."""
    grid = np.linspace(-1, 1, n)
    actions = np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2).astype(np.float32)  # row: a_2, column: a_1
    envs = {"dense (4), the task's reward": ShapedReward(ReacherEnv(), "dense", args)}
    if "proposed" in run_inputs:
        model = load_model("proposed", run_inputs["proposed"]["model_file"], args.job.fast)
        c = run_inputs["proposed"].get("c", 1.0)
        as_trained = ShapedReward(ReacherEnv(), "proposed", args, model, c=c)
        envs[f"proposed (8), as trained: c = {c:.3f}"] = as_trained
        if args.calibrate:
            envs["proposed (8), paper's psi: c = 1"] = ShapedReward(ReacherEnv(), "proposed", args, model)
    if "contrast" in run_inputs:
        contrast = run_inputs["contrast"]
        theta = load_model("contrast", contrast["model_file"], args.job.fast)
        theta0 = load_model("contrast", contrast["reference_file"], args.job.fast)
        envs["contrast, as trained: k(e) - k(e_0)"] = ShapedReward(
            ReacherEnv(), "contrast", args, theta, reference=theta0, sigma2=contrast["sigma2"]
        )

    def model_term(env, action):  # the reward of `action` in env's state, r_env taken out
        return env.branch().step(action)[1] + args.action_cost * float(np.linalg.norm(action))

    maps = {}
    for label, env in envs.items():
        rewards = np.zeros((len(points), n, n))
        experts = np.zeros((len(points), 2))
        expert_rewards = np.zeros(len(points))
        for i, (episode, step) in enumerate(points):
            env.reset(seed=seed + episode)
            for _ in range(step):
                env.step(expert_action(env.unwrapped, args.expert_gain).astype(np.float32))
            experts[i] = expert_action(env.unwrapped, args.expert_gain)
            rewards[i] = np.reshape([model_term(env, a) for a in actions], (n, n))
            expert_rewards[i] = model_term(env, experts[i].astype(np.float32))
        maps[label] = (rewards, experts, expert_rewards)
    titles = [f"episode {episode + 1}, step {step}" for episode, step in points]
    common.plot_reward_maps(Path(exp_dir) / "reward_maps.png", maps, grid, titles, "a_1 (shoulder)",
                            "a_2 (elbow)", "Reacher: the reward of every action in states of fresh expert "
                            "episodes")
    return maps


class Discriminator(nn.Module):
    """GAIfO's D(s_t, s_{t+1}): the logit of "an expert transition", from both states in expert-std units;
    two 100-unit tanh layers (DAC's)."""

    def __init__(self, mean, std):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(14, 100), nn.Tanh(), nn.Linear(100, 100), nn.Tanh(),
                                 nn.Linear(100, 1))
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, obs, next_obs):
        pair = torch.cat([(obs - self.mean) / self.std, (next_obs - self.mean) / self.std], -1)
        return self.net(pair)[..., 0]


def gaifo_for(args, run, device):
    """GAIfO's reward for train_run (common.GAIfO): this D and the expert's transitions (s_t, s_{t+1})."""
    expert_states = common.load_demos(run.demo_file, "states", dim=7)
    obs = np.concatenate([s[:-1] for s in expert_states])
    next_obs = np.concatenate([s[1:] for s in expert_states])
    d = Discriminator(obs.mean(0), obs.std(0) + 1e-6).to(device)
    expert = (torch.as_tensor(obs, device=device), torch.as_tensor(next_obs, device=device))
    return common.GAIfO(d, expert, args.gaifo_gp)


class InverseModel(nn.Module):
    """BCO's M(s_t, s_{t+1}) -> a_t, learned from the agent's own transitions: the actor's network (tanh
    output: actions in [-1, 1]) on both states in expert-std units."""

    def __init__(self, mean, std):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.tile(mean, 2), dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(np.tile(std, 2), dtype=torch.float32))
        self.actor = Actor(14, JOINTS)

    def forward(self, pair):  # pair: (N, 14), s_t and s_{t+1} side by side
        return self.actor((pair - self.mean) / self.std)


BCO_NOISE = 0.1  # std of the Gaussian noise on the cloned policy's actions in its own play


def train_bco(args, run):
    """BCO(alpha): eval_every steps of uniformly random play, then at each evaluation M is fitted on all the
    agent's own transitions so far, labels the expert's transitions with actions, and the policy (the BC
    curve's network) is cloned from them and evaluated; the next eval_every steps are its own play. Both
    networks go on from their last fit, model_epochs epochs each (as BC's). total_timesteps counts the steps
    played."""
    common.seed_everything(run.seed)
    rng = np.random.default_rng(run.seed)
    expert = common.load_demos(run.demo_file, "states", dim=7)
    expert_obs = np.concatenate([s[:-1] for s in expert])
    expert_pairs = np.concatenate([np.concatenate([s[:-1], s[1:]], 1) for s in expert])
    inverse = InverseModel(expert_obs.mean(0), expert_obs.std(0) + 1e-6)
    policy = BCPolicy(POSITION if args.model_input == "position" else list(range(7)))
    env = ReacherEnv()
    obs, _ = env.reset(seed=run.seed)
    pairs = []
    actions = []
    log = runs.MetricsLog(run.out, METRICS)
    for step in range(args.total_timesteps):
        if step < args.eval_every:  # before the first fit: uniformly random actions
            action = rng.uniform(-1, 1, JOINTS).astype(np.float32)
        else:
            with torch.no_grad():
                action = policy(torch.as_tensor(obs)[None])[0].numpy()
            action = np.clip(action + BCO_NOISE * rng.standard_normal(JOINTS), -1, 1).astype(np.float32)
        next_obs, *_ = env.step(action)
        pairs.append(np.concatenate([obs, next_obs]))
        actions.append(action)
        obs = next_obs if (step + 1) % args.episode_len else env.reset()[0]
        if (step + 1) % args.eval_every == 0 or step + 1 == args.total_timesteps:
            common.fit(inverse, np.stack(pairs), np.stack(actions), args.model_epochs, seed=step,
                       desc="BCO inverse model")
            with torch.no_grad():
                labels = inverse(torch.as_tensor(expert_pairs)).numpy()
            common.fit(policy, expert_obs, labels, args.model_epochs, seed=step, desc="BCO policy")
            score, dense_return = evaluate(policy, args, "cpu")
            log.log(step=step + 1, score=score, dense_return=dense_return)
            runs.report_progress((step + 1) % args.eval_every or args.eval_every)
    if args.job.gif:
        save_gif(policy, args, "cpu", Path(run.out) / "policy.gif")
    log.finish()


def save_gif(actor, args, device, path):
    """The greedy policy on the first evaluation episode, every other step, in real time (15 frames/s)."""
    env = ReacherEnv()
    obs, _ = env.reset(seed=EVAL_SEED)
    frames = []
    for t in range(args.episode_len):
        if t % 2 == 0:
            frames.append(env.render())
        with torch.no_grad():
            obs, *_ = env.step(actor(torch.as_tensor(obs, device=device)[None])[0].cpu().numpy())
    common.save_gif(path, frames, env.metadata["render_fps"] / 2)


if __name__ == "__main__":
    args = runs.cli(Args, PRESETS, __doc__)
    with runs.one_line_errors(args):  # a bad file, a full disk or Ctrl-C: one line, not a traceback
        main(args)
