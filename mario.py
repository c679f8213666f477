"""Super Mario Bros. 1-1 from gameplay videos: a 3D-CNN internal model of the next frame as the reward.

Kimura, Chaudhury, Tachibana, Dasgupta (2018), "Internal Model from Observations for
Reward Shaping", Section "Super Mario Bros.". `python mario.py` records 15 expert videos
of stage 1-1 (five search-based "players"), trains the internal model on the videos
only, calibrates the threshold zeta of the proposed reward from standing still at the
start, and writes runs/mario/summary.md: how the reward ranks expert play above random
play. The real NES game comes from gym-super-mario-bros (Python 3.13 or newer).
README.md explains the choices.
"""

import json
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

import common


# ---------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------
@dataclass
class Args:
    exp_name: str = "mario"
    """experiment name: outputs go to <run-dir>/<exp-name>/"""
    rewards: str = "all"
    """comma list of rewards to analyse (proposed, naive) or 'all'"""
    seeds: str = "1"
    """comma list of seeds (of the random-play episodes the reward is measured on)"""
    run_dir: str = "runs"
    """folder for runs, cached videos and models"""
    device: str = "auto"
    """auto, cpu or cuda (for the internal model)"""
    demos: str = ""
    """gameplay videos of 1-1 instead of the generated ones: .npz with 'frames' (videos, frames, H, W, 3) uint8 of any size (optional 'lengths'), or a .gif/.mp4 (imageio)"""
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
    """video frames between consecutive demonstration states: 1 for the generated videos (one frame per agent step, i.e. 6 game frames); 6 for a 60 fps recording (the paper's "36 frames" is 6 agent steps: --demo-skip 6 here)"""
    # internal model
    model_filters: int = 32
    """filters of each 3-D conv layer (paper: 32)"""
    model_epochs: int = 10
    """training epochs of the internal model"""
    # evaluation of the reward
    eval_episodes: int = 5
    """random-play episodes per seed that the reward is compared on"""

    @property
    def reward_list(self):
        return common.parse_list(self.rewards, ["proposed", "naive"], "rewards")

    @property
    def seed_list(self):
        return common.parse_seeds(self.seeds)

    def validate(self):
        for name in ("episode_len", "action_repeat", "n_videos", "search_budget", "demo_skip", "model_filters",
                     "model_epochs", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1")


# ---------------------------------------------------------------------------
# Environment: the real NES game (gym-super-mario-bros), the paper's wrappers
# ---------------------------------------------------------------------------
ACTIONS = [["NOOP"], ["up"], ["down"], ["left"], ["left", "A"], ["left", "B"], ["left", "A", "B"], ["right"],
           ["right", "A"], ["right", "B"], ["right", "A", "B"], ["A"], ["B"], ["A", "B"]]  # the paper's 14
NOOP, RIGHT, RIGHT_A, RIGHT_B, RIGHT_A_B, LEFT = 0, 7, 8, 9, 10, 3
OBS_SIZE, STACK = 42, 4


def require_mario():
    """gym-super-mario-bros >= 9 (Gymnasium API, ROM inside the wheel) needs Python >= 3.13."""
    if sys.version_info < (3, 13):
        raise SystemExit(f"error: mario.py needs Python 3.13 or newer for gym-super-mario-bros >= 9 (this is "
                         f"{sys.version.split()[0]}); e.g. python3.13 -m venv .venv313 && .venv313/bin/pip install "
                         "-r requirements.txt")
    try:
        import gym_super_mario_bros
        from nes_py.wrappers import JoypadSpace
    except ImportError:
        raise SystemExit("error: mario.py needs gym-super-mario-bros >= 9: pip install -r requirements.txt") from None
    return gym_super_mario_bros, JoypadSpace


class ActionRepeat(gym.Wrapper):
    """Each action held for `repeat` emulator frames (paper: 6); rewards summed; stops at a
    termination. The observation is the last frame, copied: the emulator returns a view
    of its screen buffer, which the next frame overwrites."""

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
    actions, xs, trail, fails = [], [], [], Counter()
    best, steps = ([], 0), 0
    while steps < budget:
        trail.append((nes.dump_state(), len(actions)))
        action, hold = player.next_move(rng)
        if action in (RIGHT_A, RIGHT_A_B) and actions and actions[-1] in (RIGHT_A, RIGHT_A_B):
            actions.append(RIGHT_B if action == RIGHT_A_B else RIGHT)  # release A: a new jump needs a new press
            _, _, terminated, _, info = env.step(actions[-1])
            xs.append(info["x_pos"])
            steps += 1
        else:
            terminated, info = False, None
        for _ in range(hold if not terminated else 0):
            _, _, terminated, truncated, info = env.step(action)
            actions.append(action)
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
    obs, _ = env.reset()
    frames = [obs]
    for action in actions:
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        if terminated or truncated:
            break
    half = lambda f: f.reshape(120, 2, 128, 2, 3).mean((1, 3)).round().astype(np.uint8)
    return np.stack([half(f) for f in frames]), info


def generate_videos(args, seed=12345):
    """15 videos, three per player, each one episode of 1-1: RGB frames only."""
    env, videos, report = make_env(args, stack=False), [], []
    for k in range(args.n_videos):
        player, rng = PLAYERS[k % len(PLAYERS)], np.random.default_rng(seed + k)
        start = time.time()
        actions, flag, x = search_play(env, player, rng, args.search_budget)
        frames, info = record(env, actions)
        videos.append(frames)
        report.append(dict(player=player.name, x=int(info["x_pos"]), flag=bool(info["flag_get"]), frames=len(frames),
                           seconds=round(time.time() - start, 1)))
        print(f"video {k + 1}: {player.name}, x {info['x_pos']}, flag {info['flag_get']}, {len(frames)} frames")
    env.close()
    return videos, report


def expert_data(args, cache):
    """Demonstration frames (gray 42x42) per video, every demo-skip-th frame; videos only."""
    if args.demos:
        videos, key, report = common.load_videos(args.demos), "file-" + common.file_hash(args.demos), []
    else:
        key = common.config_hash("videos", args.n_videos, args.search_budget, args.action_repeat, args.episode_len)
        path = cache / f"expert_videos_{key}.npz"
        if not path.exists():
            videos, report = generate_videos(args)
            lengths = np.array([len(v) for v in videos])
            frames = np.zeros((len(videos), lengths.max()) + videos[0].shape[1:], np.uint8)
            for i, v in enumerate(videos):
                frames[i, :len(v)] = v
            common.save_npz(path, frames=frames, lengths=lengths)
            common.atomic_write(path.with_suffix(".json"), lambda tmp: Path(tmp).write_text(json.dumps(report)))
        videos, report = common.load_videos(path), json.loads(path.with_suffix(".json").read_text())
    demos = [np.stack([common.gray_resize(f, OBS_SIZE) for f in v[::args.demo_skip]]) for v in videos]
    if sum(max(len(d) - 1, 0) for d in demos) < 1:
        raise common.DemoError(f"{args.demos or 'videos'}: too few frames for one transition at --demo-skip {args.demo_skip}")
    return demos, key, report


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


def train_internal_model(args, cache, demos, demo_key):
    """Train theta' (or load it) on every video but the last, which measures its error."""
    key = common.config_hash("model", demo_key, args.demo_skip, args.model_filters, args.model_epochs)
    path = cache / f"internal_model_{key}.pt"
    train = demos[:-1] if len(demos) > 1 else demos
    if not path.exists():
        common.seed_everything(0)
        x = np.concatenate([stack(d)[:-1] for d in train])
        y = np.concatenate([d[1:] for d in train]).astype(np.float32) / 255.0
        model = InternalModel(args.model_filters)
        losses = common.fit(model, x, y, args.model_epochs, batch_size=32, desc="train internal model")
        print(f"internal model: trained on {len(x)} transitions, final loss {losses[-1]:.5f}")
        common.save_torch(path, model.state_dict())
    return path


def load_internal_model(path, filters):
    model = InternalModel(filters)
    model.load_state_dict(common.load_torch(path))
    return model.eval()


# ---------------------------------------------------------------------------
# Reward functions; the paper's equation numbers
# ---------------------------------------------------------------------------
def proposed_reward(e, zeta):
    """(17) r = max(0, -||s'_{t+1} - theta'(s_t)|| + zeta)."""
    return -common.psi_hinge(e, zeta)


def naive_reward(e):
    """The naive linear variant the paper tried first: r = -||s'_{t+1} - theta'(s_t)|| + 1."""
    return 1.0 - common.psi_linear(e)


def play_errors(env, model, policy, episodes=1, steps=None, seed=0):
    """Model errors along episodes of `policy` (obs -> action), and the x positions reached."""
    rng, errors, xs = np.random.default_rng(seed), [], []
    for _ in range(episodes):
        obs, info = env.reset()
        for _ in range(steps or 10 ** 9):
            next_obs, _, terminated, truncated, info = env.step(policy(obs, rng))
            errors.append(float(prediction_error(model, obs[None], next_obs[-1][None])[0]))
            obs = next_obs
            if terminated or truncated:
                break
        xs.append(info["x_pos"])
    return np.array(errors), xs


def calibrate_zeta(env, model, steps=100):
    """zeta: the error of standing still at the start (paper). The smallest error over
    `steps` NOOP steps, so that standing still earns no proposed reward."""
    errors, _ = play_errors(env, model, lambda obs, rng: NOOP, steps=steps)
    return float(errors.min())


# ---------------------------------------------------------------------------
# The reward's analysis (held-out expert play against random play) and main
# ---------------------------------------------------------------------------
def analyse_reward(args, model, demos):
    """The rewards on held-out expert transitions, random play, standing still and running right."""
    env = make_env(args)
    zeta = calibrate_zeta(env, model)
    held_out = demos[-1]
    expert = prediction_error(model, stack(held_out)[:-1], held_out[1:])
    random_play, random_x = [], []
    for seed in args.seed_list:
        e, xs = play_errors(env, model, lambda obs, rng: int(rng.integers(len(ACTIONS))), args.eval_episodes, seed=seed)
        random_play.append(e)
        random_x += xs
    random_play = np.concatenate(random_play)
    still, _ = play_errors(env, model, lambda obs, rng: NOOP, steps=100)
    right, right_x = play_errors(env, model, lambda obs, rng: RIGHT_B, steps=100)
    env.close()
    out = {"zeta": zeta, "expert_error_median": float(np.median(expert)), "random_error_median": float(np.median(random_play)),
           "random_play_x_mean": float(np.mean(random_x)), "random_play_x_max": int(np.max(random_x))}
    rewards = {"proposed": lambda e: proposed_reward(e, zeta), "naive": naive_reward}
    for name in args.reward_list:
        r = rewards[name]
        re, rr = r(expert), r(random_play)
        out[name] = {"expert_mean": float(re.mean()), "random_mean": float(rr.mean()),
                     "margin": float(re.mean() - rr.mean()), "auc": float((re[:, None] > rr[None, :]).mean()),
                     "standing_still_100_steps": float(r(still).sum()), "running_right_100_steps": float(r(right).sum())}
    return out


def write_summary(exp_dir, args, report, results, train_frames):
    lines = [f"# Super Mario Bros. 1-1: the internal-model reward from {args.n_videos if not args.demos else 'your'} "
             "videos\n", "Expert videos (search-based players with save states):\n",
             "| video | player | x reached | flag | frames |", "|---|---|---|---|---|"]
    lines += [f"| {i + 1} | {r['player']} | {r['x']} | {r['flag']} | {r['frames']} |" for i, r in enumerate(report)]
    lines += ["", f"Internal model: trained on {train_frames} transitions; held-out video's error (RMS per pixel, "
              f"intensities 0-1): median {results['expert_error_median']:.4f}; random play: median "
              f"{results['random_error_median']:.4f} (random play reaches x {results['random_play_x_mean']:.0f} on "
              f"average, {results['random_play_x_max']} at most).", "",
              f"zeta (standing still at the start, calibrated): {results['zeta']:.4f} (paper: 0.025)", "",
              "| reward | held-out expert (mean per step) | random play | margin | expert > random (AUC) | "
              "standing still, 100 steps | running right, 100 steps |", "|---|---|---|---|---|---|---|"]
    for name in args.reward_list:
        r, label = results[name], {"proposed": "proposed (17) max(0, -e + zeta)", "naive": "naive -e + 1"}[name]
        lines.append(f"| {label} | {r['expert_mean']:.4f} | {r['random_mean']:.4f} | {r['margin']:.4f} | "
                     f"{r['auc']:.3f} | {r['standing_still_100_steps']:.3f} | {r['running_right_100_steps']:.3f} |")
    text = "\n".join(lines) + "\n"
    common.atomic_write(exp_dir / "summary.md", lambda tmp: Path(tmp).write_text(text))
    common.atomic_write(exp_dir / "results.json", lambda tmp: Path(tmp).write_text(json.dumps(results, indent=1)))
    return text


def main(args):
    require_mario()
    torch.set_num_threads(os.cpu_count() or 1)
    cache, exp_dir = Path(args.run_dir) / "cache" / "mario", Path(args.run_dir) / args.exp_name
    demos, demo_key, report = expert_data(args, cache)
    model = load_internal_model(train_internal_model(args, cache, demos, demo_key), args.model_filters)
    model.to(common.pick_device(args.device))
    results = analyse_reward(args, model, demos)
    print(write_summary(exp_dir, args, report, results, sum(len(d) - 1 for d in demos[:-1])))
    print(f"wrote {exp_dir / 'summary.md'}")


if __name__ == "__main__":
    common.run_main(Args, main)
