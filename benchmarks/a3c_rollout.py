"""One A3C rollout of every Mario curve, through mario.a3c_worker itself: the loss terms, the gradients and
the shared model after its one Adam step, saved to compare two checkouts bit for bit.

    python mario.py --preset smoke --workers 1 --run-dir R        # in each checkout: its models
    python benchmarks/a3c_rollout.py R OUT.pt [FOLDER]            # FOLDER: that checkout (default: this one)
    python benchmarks/a3c_rollout.py --compare A.pt B.pt          # bit-identical, curve by curve?

The worker runs in this process (no Hogwild race): 20 agent steps, one update. Checkouts from before
runs.Run's named fields (model, reference, zeta, sigma2) are given (model, calibration) instead; those
from before GAIfO take the shared model and its Adam state as two arguments, not `nets`.
"""

import dataclasses
import inspect
import json
import multiprocessing as mp
import os
import sys
from pathlib import Path

import torch

CURVES = ("position", "score", "curiosity", "proposed", "contrast")


def rollout(run_dir, folder):
    sys.path.insert(0, str(folder))
    os.chdir(folder)
    import common
    import mario
    import runs

    analysis = json.loads((Path(run_dir) / "mario_smoke" / "reward_analysis.json").read_text())
    theta, theta0 = (str(Path(run_dir) / "cache" / "mario" / name) for name in analysis["models"])
    run_fields = {f.name for f in dataclasses.fields(runs.Run)}
    named = bool({"reference", "reference_file"} & run_fields)
    model, reference = ("model", "reference")
    if "model_file" in run_fields:  # since the fields name files
        model, reference = ("model_file", "reference_file")
    args = dataclasses.replace(mario.Args(), rollout_len=20, total_timesteps=20, eval_every=20,
                               model_filters=4, job=runs.RunOptions(workers=1))
    results = {}
    for reward in CURVES:
        if named:
            fields = {"proposed": {model: theta, "zeta": analysis["zeta"]},
                      "contrast": {model: theta, reference: theta0, "sigma2": analysis["sigma2"]}}
            run = runs.Run(reward, 1, str(Path(run_dir) / "rollout"), **fields.get(reward, {}))
        else:
            fields = {"proposed": (theta, {"zeta": analysis["zeta"]}),
                      "contrast": ((theta, theta0), {"sigma2": analysis["sigma2"]})}
            run = runs.Run(reward, 1, str(Path(run_dir) / "rollout"), *fields.get(reward, (None, {})))
        common.seed_everything(1)
        shared = mario.ActorCritic(reward == "curiosity").share_memory()
        state = mario.shared_adam_state(shared)
        ctx = mp.get_context("fork")
        counter, stats, stop, errors = ctx.Value("l", 0), ctx.Array("d", 5), ctx.Event(), ctx.Queue()
        worker = inspect.signature(mario.a3c_worker).parameters
        if "errors" not in worker:  # mario.train_run starts the processes: errors are the caller's
            mario.a3c_worker(0, args, run, {"model": (shared, state)}, None, counter, stats, stop)
        elif "nets" in worker:  # since GAIfO: {name: (net, Adam state)}
            mario.a3c_worker(0, args, run, {"model": (shared, state)}, None, counter, stats, stop, errors)
        else:
            mario.a3c_worker(0, args, run, shared, state, counter, stats, stop, errors)
        if not errors.empty():
            raise SystemExit(errors.get())
        results[reward] = {"stats": torch.tensor(stats[:], dtype=torch.float64),
                           "grads": [p.grad.clone() for p in shared.parameters()],
                           "params": [p.detach().clone() for p in shared.parameters()]}
        print(f"{reward}: steps, reward sum, policy loss, value loss, entropy {list(stats[:])}")
    return results


def compare(a, b):
    a, b = (torch.load(path, weights_only=True) for path in (a, b))
    for reward in CURVES:
        same = all(torch.equal(x, y) for key in ("grads", "params") for x, y in zip(a[reward][key],
                                                                                   b[reward][key]))
        same = same and torch.equal(a[reward]["stats"], b[reward]["stats"])
        print(f"{reward}: {'bit-identical' if same else 'DIFFERENT'} loss terms, gradients and update "
              f"({len(a[reward]['grads'])} tensors)")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--compare"]:
        compare(*sys.argv[2:4])
    else:
        out = Path(sys.argv[2]).resolve()
        folder = Path(sys.argv[3] if len(sys.argv) > 3 else Path(__file__).resolve().parent.parent).resolve()
        torch.save(rollout(Path(sys.argv[1]).resolve(), folder), out)
