"""Threads: each script's internal-model fit and one RL interval, on an idle machine and beside a busy loop
on every core, with 1 thread and with one a CPU (torch's default wait policy, and OMP_WAIT_POLICY=PASSIVE).

    python benchmarks/threads.py                  # every step: about 12 min on 2 cores
    python benchmarks/threads.py reacher_fit      # some of them: reacher_fit mover_fit flappy_fit mario_fit
                                                  # reacher_rl mover_rl flappy_rl flappy_resize

Each measurement is a fresh process (OpenMP reads its wait policy when torch is loaded). A fit is timed
from its first epoch to its last (its data made and cached first, untimed); "weights" is a digest of the
trained model, to see whether the thread count changes the rounding. An RL interval is train_run of the
hand-crafted curve for one evaluation interval in one thread, as every run has (runs.init_worker, and
one BLAS thread for numpy: runs.one_blas_thread_per_child). The busy machine: one Python busy loop per
CPU of this process (runs.cpus()), started before the step and stopped after it: two processes per
core. A script's own runs sleep while they wait (the OMP_WAIT_POLICY it sets); "default" is torch's.
flappy_resize: Flappy Bird frames made 80 x 80 gray (common.gray_resize, two matrix products in numpy),
with numpy's BLAS (OpenBLAS) on 1 thread and on one a CPU; every script sets it to one before numpy loads.
"""

import hashlib
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FITS = ["reacher_fit", "mover_fit", "flappy_fit", "mario_fit"]
RL = ["reacher_rl", "mover_rl", "flappy_rl"]
RESIZE = ["flappy_resize"]


def fit(task):
    """(seconds, weights digest) of one internal-model fit, its data cached first (untimed)."""
    import numpy as np

    cache = ROOT / "runs" / "cache" / "threads"
    if task == "reacher_fit":
        import reacher

        args = replace(reacher.Args(), n_demos=100, model_epochs=2)
        states, _, _ = reacher.expert_data(args, cache)
        flat = np.concatenate(states)

        def train():
            return reacher.train_theta(args, states, flat.mean(0), flat.std(0) + 1e-6)
    elif task == "mover_fit":
        import mover

        args = replace(mover.Args(), n_demos=60, model_epochs=2)
        episodes, _ = mover.expert_data(args, cache)

        def train():
            return mover.train_theta(args, episodes, "proposed")
    elif task == "flappy_fit":
        import flappy

        args = replace(flappy.Args(), n_demos=2, episode_len=400, model_epochs=2)
        demos, _ = flappy.expert_data(args, cache)

        def train():
            return flappy.train_theta(args, demos["frames"], demos["heights"])
    else:  # Mario's 3D-CNN on random frames: the same arithmetic as on the videos' (no game needed)
        import mario

        rng = np.random.default_rng(0)
        size = (150, mario.OBS_SIZE, mario.OBS_SIZE)
        episodes = [rng.integers(0, 256, size, dtype=np.uint8) for _ in range(2)]
        args = replace(mario.Args(), model_epochs=1)

        def train():
            return mario.train_theta(args, episodes, "internal model")
    start = time.perf_counter()
    file = train()
    seconds = time.perf_counter() - start
    weights = b"".join(v.numpy().tobytes() for v in file["state"].values())
    return seconds, hashlib.md5(weights).hexdigest()[:10]


def rl(task):
    """(seconds, metrics digest) of train_run of the hand-crafted curve for one evaluation interval."""
    import runs

    name = task.removesuffix("_rl")
    module = __import__(name)
    reward = {"reacher": "dense", "mover": "dense", "flappy": "game"}[name]
    steps = {"reacher": 2000, "mover": 2000, "flappy": 4000}[name]
    args = replace(module.Args(), total_timesteps=steps, eval_every=steps, learning_starts=500,
                   eval_episodes=2)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        module.train_run(args, runs.Run(reward, 1, tmp))
        seconds = time.perf_counter() - start
        return seconds, hashlib.md5((Path(tmp) / "metrics.csv").read_bytes()).hexdigest()[:10]


def resize(task):
    """(seconds, digest) of 500 Flappy Bird frames (50 different ones) made 80 x 80 gray."""
    import numpy as np

    import common
    import flappy

    env, rng, frames = flappy.FlappyBirdEnv(), np.random.default_rng(0), []
    env.reset(seed=0)
    while len(frames) < 50:
        frames.append(env.render())
        if env.step(int(rng.random() < 0.15))[2]:
            env.reset()
    start = time.perf_counter()
    gray = [common.gray_resize(frames[i % 50], flappy.OBS_SIZE) for i in range(500)]
    seconds = time.perf_counter() - start
    return seconds, hashlib.md5(b"".join(g.tobytes() for g in gray)).hexdigest()[:10]


def child(task, threads):
    sys.path.insert(0, str(ROOT))
    os.chdir(ROOT)
    import torch

    torch.set_num_threads(threads)
    seconds, digest = fit(task) if task in FITS else resize(task) if task in RESIZE else rl(task)
    print(json.dumps({"seconds": seconds, "digest": digest}))


def busy_loop():
    while True:
        pass


def measure(task, threads, policy, busy):
    """Seconds and digest of one step in a fresh process; `busy`: beside a busy loop on every CPU."""
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    if task in RL:  # as every run's worker has them (runs.one_blas_thread_per_child): numpy's BLAS too
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if task in RESIZE:  # here the thread count is numpy's BLAS's
        env["OPENBLAS_NUM_THREADS"] = str(threads)
    hogs = [mp.Process(target=busy_loop, daemon=True) for _ in range(cpus() if busy else 0)]
    for hog in hogs:
        hog.start()
    try:
        out = subprocess.run([sys.executable, __file__, "--child", task, str(threads)], env=env, check=True,
                             capture_output=True, text=True).stdout
    finally:
        for hog in hogs:
            hog.terminate()
            hog.join()
    return json.loads(out.strip().splitlines()[-1])


def cpus():
    sys.path.insert(0, str(ROOT))
    import runs

    return runs.cpus()


def main(tasks):
    n = cpus()
    print(f"{n} CPUs (runs.cpus()); busy: {n} busy loops beside the step\n")
    print("| step | threads | wait policy | idle, s | busy, s | busy / idle | weights or metrics |")
    print("|---|---|---|---|---|---|---|")
    for task in tasks:
        configs = [(1, "")] if task in RL else [(1, ""), (n, "")] if task in RESIZE else [
            (1, ""), (n, ""), (n, "PASSIVE")]
        for threads, policy in configs:
            idle = measure(task, threads, policy, busy=False)
            busy = measure(task, threads, policy, busy=True)
            digests = " / ".join({idle["digest"], busy["digest"]})  # one: the load changes no rounding
            ratio = busy["seconds"] / idle["seconds"]
            print(f"| {task} | {threads} | {policy or 'default'} | {idle['seconds']:.1f} | "
                  f"{busy['seconds']:.1f} | {ratio:.1f}x | {digests} |", flush=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        child(sys.argv[2], int(sys.argv[3]))
    else:
        unknown = set(sys.argv[1:]) - set(FITS + RL + RESIZE)
        if unknown:
            raise SystemExit(f"unknown step(s) {sorted(unknown)}: choose from {' '.join(FITS + RL + RESIZE)}")
        main(sys.argv[1:] or FITS + RL + RESIZE)
