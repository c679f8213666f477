"""GAIfO's gradient-penalty weight, chosen per task by how well D separates (issue: a D that is blind).

For each weight, D (the script's Discriminator, its Adam at common.GAIFO_LR) is trained as a GAIfO run
trains it at its start: `updates` steps, each on a batch of the agent's own transitions (uniformly random
play, the agent's first policy) against as many of the expert's. Then its reward ranks held-out expert
transitions against held-out random ones: the AUC (0.5: blind, 1: separates). The weight a script uses
(its `gaifo_gp` default) is the largest whose AUC is at least 0.95, so that D is as smooth as the penalty
makes it while it still tells the expert from random play; where no weight gets there, the one with the
best AUC. The weights are tried from the largest down, and the first that separates ends the search.
Writes benchmarks/gaifo_penalty.json (docs/state_only.md quotes it).

    python benchmarks/gaifo_penalty.py reacher mover flappy   # Python 3.11 or 3.13
    .venv313/bin/python benchmarks/gaifo_penalty.py mario      # mario.py needs Python 3.13
"""
import argparse
import importlib
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import common  # noqa: E402

WEIGHTS = (10.0, 1.0, 0.1, 0.01, 0.0)
SEPARATES = 0.95  # the AUC a weight must keep
OUT = ROOT / "benchmarks" / "gaifo_penalty.json"


def pairs(episodes):
    """(s_t, s_{t+1}) of each step of these episodes (vector states), as two tensors."""
    first = np.concatenate([s[:-1] for s in episodes])
    second = np.concatenate([s[1:] for s in episodes])
    return torch.as_tensor(first, dtype=torch.float32), torch.as_tensor(second, dtype=torch.float32)


def vector_task(module, expert_episodes, random_episodes, episode_len):
    """What D is trained and measured on, for a task of vector states: make_d() a fresh D; expert, held:
    the expert's transitions D trains on and those held out; agent, fresh: random play's, the same;
    ends: the last states of the random episodes that ended before their time limit (a collision);
    pair(s, s_next): transitions as D reads them; batch: the learner's batch size."""
    cut = int(len(expert_episodes) * 0.9)
    train, held = pairs(expert_episodes[:cut]), pairs(expert_episodes[cut:])
    mean, std = train[0].mean(0).numpy(), train[0].std(0).numpy() + 1e-6
    rcut = int(len(random_episodes) * 0.9)
    ends = [e[-1] for e in random_episodes if len(e) - 1 < episode_len]
    return dict(make_d=lambda: module.Discriminator(mean, std), expert=train, held=held,
                agent=pairs(random_episodes[:rcut]), fresh=pairs(random_episodes[rcut:]), batch=64,
                ends=torch.as_tensor(np.array(ends), dtype=torch.float32).view(-1, train[0].shape[1]),
                pair=lambda s, s_next: (s, s_next))


def frames_task(module, videos, random_videos, stack, transition, pair, episode_len):
    """The same for a task of frames: D reads one tensor a transition (the script's `transition` of a
    video's states, `pair` of two batches of states)."""
    def rows(frames):
        return (torch.cat([transition(stack(f)) for f in frames]),)

    ends = [stack(f)[-1] for f in random_videos if len(f) - 1 < episode_len]
    return dict(make_d=module.Discriminator, expert=rows(videos[:-1]), held=rows(videos[-1:]),
                agent=rows(random_videos[:-2]), fresh=rows(random_videos[-2:]), batch=32,
                ends=torch.as_tensor(np.array(ends)), pair=pair)


def task(name):
    """A task's data for D (vector_task's), from its script: the expert's demonstrations (cached where the
    script caches them) and uniformly random play."""
    module = importlib.import_module(name)
    args = module.Args()
    cache = ROOT / "runs" / "cache" / name
    cache.mkdir(parents=True, exist_ok=True)
    if name == "reacher":
        return vector_task(module, module.generate_demos(args)[0], module.random_play(args, 100, seed=1),
                           args.episode_len)
    if name == "mover":
        (states, lengths), _ = module.generate_demos(args)
        return vector_task(module, [s[:m] for s, m in zip(states, lengths)],
                           module.random_play(args, 200, seed=1), args.episode_len)
    if name == "flappy":
        videos = module.expert_data(args, cache)[0]["frames"]
        played = module.process_videos(module.random_play(args, 6000, seed=1, flap_probability=0.5),
                                       source="analysis")[0]
        return frames_task(module, videos, played, module.stack, lambda s: module.transition(s[:-1], s[1:]),
                           lambda s, s_next: (module.transition(s, s_next),), args.episode_len)
    videos = module.expert_data(args, cache)[0]
    played = module.random_play(args, 6000, seed=1)
    played = [f[:m] for f, m in zip(played["frames"], played["lengths"])]
    return frames_task(module, videos, played, module.stack, module.transition,
                       lambda s, s_next: (torch.cat([torch.as_tensor(s), torch.as_tensor(s_next)[:, -1:]], 1),),
                       args.episode_len)


def measure(name, updates):
    data = task(name)
    out = {}
    for weight in WEIGHTS:
        common.seed_everything(0)
        gaifo = common.GAIfO(data["make_d"](), data["expert"], weight)
        rng = np.random.default_rng(0)
        for _ in range(updates):
            idx = torch.as_tensor(rng.integers(0, len(data["agent"][0]), data["batch"]))
            gaifo.update(tuple(v[idx] for v in data["agent"]), rng)
        auc = common.auc(gaifo.reward(*data["held"]).numpy(), gaifo.reward(*data["fresh"]).numpy())
        out[str(weight)] = round(float(auc), 4)
        print(f"{name}: penalty weight {weight:g}: held-out AUC {auc:.4f}", flush=True)
        if auc >= SEPARATES:  # the largest weight that separates: the smaller ones are not needed
            break
    good = [float(w) for w, auc in out.items() if auc >= SEPARATES]
    chosen = max(good) if good else float(max(out, key=out.get))
    return dict(auc=out, chosen=chosen, updates=updates)


def main():
    torch.set_num_threads(1)  # one core, as a run's process has it (beside the runs on the other)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scripts", nargs="+", choices=["reacher", "mover", "flappy", "mario"])
    parser.add_argument("--updates", type=int, default=1500, help="D's steps before the AUC (default 1500)")
    options = parser.parse_args()
    for name in options.scripts:
        measured = measure(name, options.updates)
        results = common.read_json(OUT) if OUT.exists() else {}  # read now: another task's may be new
        results[name] = measured
        common.atomic_write(OUT, lambda tmp: Path(tmp).write_text(json.dumps(results, indent=1) + "\n"))
        print(f"{name}: weight {results[name]['chosen']:g} ({OUT.name})")


if __name__ == "__main__":
    main()
