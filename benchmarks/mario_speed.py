"""How fast the pieces of mario.py run on this machine, one process, one thread.

    python benchmarks/mario_speed.py [--seconds 10]

Prints emulator frames per second (the unwrapped NES env, holding right+B), agent steps per
second (the full wrapper stack of mario.py: 14 actions, 6 frames each, 4 x 42 x 42 gray,
random actions), and the per-step cost of the A3C network and of the 3D-CNN reward.
Timings are for the machine at the time: run it on an idle machine.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import mario  # noqa: E402


def rate(fn, seconds):
    """Calls of fn per second over `seconds` (after one warm-up call)."""
    fn()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds per measurement")
    seconds = parser.parse_args().seconds
    torch.set_num_threads(1)
    args = mario.Args()
    rng = np.random.default_rng(0)
    raw = mario.make_env(args, stack=False).unwrapped  # one emulator frame per step
    raw.reset()

    def step_raw():  # right + B held (nes-py's button bits)
        return raw.step(0b10000010)[2] and raw.reset()

    env = mario.make_env(args)
    env.reset()

    def step_env():
        return env.step(int(rng.integers(14)))[2] and env.reset()

    net = mario.ActorCritic()
    obs = torch.as_tensor(env.reset()[0][None])

    def a3c_step():  # one forward with the graph kept, and a twentieth of a rollout's backward
        loss = sum(net(obs)[1].sum() for _ in range(20))
        loss.backward()

    theta = mario.InternalModel(args.model_filters).eval()
    batch = np.repeat(obs.numpy(), 20, axis=0)
    video_reward = mario.VideoReward("proposed", mario.InternalModel(args.model_filters).eval(), zeta=0.1)

    def reward_batch():  # the model's own memory format, as the reward analyses use it
        return mario.prediction_error(theta, batch, batch[:, -1])

    def video_reward_batch():  # channels-last weights, as the A3C workers' VideoReward
        return video_reward(batch, batch[:, -1])

    print("| what | per second |\n|---|---|")
    print(f"| emulator frames (unwrapped, right+B) | {rate(step_raw, seconds):.0f} |")
    print(f"| agent steps (wrappers, random actions) | {rate(step_env, seconds):.0f} |")
    print(f"| A3C network, forward + backward, steps | {20 * rate(a3c_step, seconds):.0f} |")
    print(f"| 3D-CNN reward ({args.model_filters} filters), transitions in batches of 20 | "
          f"{20 * rate(reward_batch, seconds):.0f} |")
    print(f"| the same, channels-last weights (VideoReward in the A3C workers) | "
          f"{20 * rate(video_reward_batch, seconds):.0f} |")
    video_reward.bfloat16 = True
    print(f"| the same in bfloat16 (--fast) | {20 * rate(video_reward_batch, seconds):.0f} |")


if __name__ == "__main__":
    main()
