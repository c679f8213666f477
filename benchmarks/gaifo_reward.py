"""What a GAIfO run's discriminator pays, from a checkpoint of the run: why a GAIfO curve fails.

D's reward (its logit, log D - log(1 - D)) is measured at the checkpoint's step on the expert's transitions,
on uniformly random play, and on DAC's absorbing state: the self-loop (s_a, s_a), and random play's ends
into it (s_T, s_a) where the task's episodes can end early. Beside them, the agent's own: the mean reward its
training steps were paid in the interval before the checkpoint (its metrics' reward_mean), and D's accuracy
there (d_expert_acc, d_agent_acc). Writes benchmarks/gaifo_reward.json ({task: {run: ...}}); the figure's
pages quote it.

A finished run removes its checkpoints; a run stopped (Ctrl-C) keeps its last one:

    python flappy.py --rewards gaifo --seeds 1     # stopped with Ctrl-C after an evaluation
    python benchmarks/gaifo_reward.py flappy runs/flappy/gaifo/seed1
    python benchmarks/gaifo_reward.py flappy runs/flappy/gaifo/seed1 --checkpoint copy.pt   # a kept copy
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import common  # noqa: E402
import plots  # noqa: E402
from gaifo_penalty import task  # noqa: E402

OUT = ROOT / "benchmarks" / "gaifo_reward.json"


def mean_reward(d, rows):
    with torch.no_grad():
        return round(float(d(*rows).mean()), 3)


def measure(run, checkpoint, data):
    """D's mean reward at the checkpoint on each kind of transition, and the run's own measures there: the
    row of its metrics at the checkpoint's step or the last before it."""
    state = common.read_pt(checkpoint)
    d = data["make_d"]()
    d.load_state_dict(state["modules"]["d"])
    d.eval()
    out = {"step": int(state["step"]), "expert": mean_reward(d, data["expert"]),
           "random play": mean_reward(d, data["agent"])}
    if len(data["ends"]):  # DAC's absorbing state s_a, all zeros
        zero = torch.zeros_like(data["ends"])
        out["random play into s_a"] = mean_reward(d, data["pair"](data["ends"], zero))
        out["s_a to s_a"] = mean_reward(d, data["pair"](zero[:1], zero[:1]))
    metrics = run / "metrics.csv" if (run / "metrics.csv").exists() else run / "metrics.partial.csv"
    rows = plots.read_metrics(metrics)
    i = int(np.searchsorted(rows["step"], out["step"], side="right")) - 1
    out.update({"row": int(rows["step"][i]), "agent (reward_mean)": round(float(rows["reward_mean"][i]), 3),
                "d_expert_acc": round(float(rows["d_expert_acc"][i]), 4),
                "d_agent_acc": round(float(rows["d_agent_acc"][i]), 4)})
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("script", choices=["reacher", "mover", "flappy", "mario"])
    parser.add_argument("runs", nargs="+", help="GAIfO run folders (runs/<experiment>/gaifo/seed<k>)")
    parser.add_argument("--checkpoint", nargs="*", default=None,
                        help="checkpoint files, one a run (default: each run's checkpoint.pt)")
    parser.add_argument("--wait", action="store_true",
                        help="the task's data first, then wait until each run has finished (its metrics.csv)")
    options = parser.parse_args()
    if options.checkpoint is not None and len(options.checkpoint) != len(options.runs):
        parser.error(f"--checkpoint: {len(options.checkpoint)} files for {len(options.runs)} runs (one a run)")
    torch.set_num_threads(1)
    data = task(options.script)
    found = {}
    for k, folder in enumerate(options.runs):
        folder = Path(folder)
        while options.wait and not (folder / "metrics.csv").exists():
            time.sleep(30)
        checkpoint = Path(options.checkpoint[k]) if options.checkpoint else folder / "checkpoint.pt"
        found[folder.name] = measure(folder, checkpoint, data)
        print(options.script, folder.name, found[folder.name], flush=True)
    results = common.read_json(OUT) if OUT.exists() else {}
    results[options.script] = found
    common.atomic_write(OUT, lambda tmp: Path(tmp).write_text(json.dumps(results, indent=1) + "\n"))


if __name__ == "__main__":
    main()
