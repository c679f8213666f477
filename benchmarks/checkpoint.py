"""What a run's checkpoint costs, per script, at the default settings: its size and the time to write and
to read it back.

    python benchmarks/checkpoint.py [reacher mover flappy]     # Python 3.11 venv
    python benchmarks/checkpoint.py mario                      # Python 3.13 venv (the game)

reacher, mover, flappy: one real training run of the script's default Args with the hand-crafted reward,
stopped right after its first checkpoint (the first episode start after the first evaluation), which
saves the networks, the optimizers and the replay slots of one evaluation interval; the replay on disk
at the end of a default run is that interval's file times the number of intervals (each checkpoint
writes only the slots written since the one before). mario: the evaluator's checkpoint (the snapshot of
the shared model and Adam's state) of a fresh ActorCritic of every curve. Timings are for the machine at
the time: run it on an idle machine.
"""

import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import runs  # noqa: E402

HAND_CRAFTED = {"reacher": "dense", "mover": "dense", "flappy": "game"}


class Stop(Exception):
    pass


def measure_rl(name):
    module = __import__(name)
    args = module.Args()
    torch.set_num_threads(1)
    save = runs.save_checkpoint
    timed = {}

    def save_and_stop(out, step, *rest, **values):
        start = time.perf_counter()
        save(out, step, *rest, **values)
        timed["write"] = time.perf_counter() - start
        timed["step"] = step
        raise Stop

    runs.save_checkpoint = save_and_stop  # the run stops once it has written its first checkpoint
    with tempfile.TemporaryDirectory() as tmp:
        run = runs.Run(HAND_CRAFTED[name], 1, tmp)
        start = time.perf_counter()
        try:
            module.train_run(args, run)
        except Stop:
            pass
        train = time.perf_counter() - start
        runs.save_checkpoint = save
        out = Path(tmp)
        replay = sum(p.stat().st_size for p in (out / "replay").glob("*.npz"))
        checkpoint = (out / "checkpoint.pt").stat().st_size
        load = runs.load_checkpoint

        def load_and_stop(*given):  # the same run again, stopped once it has read its checkpoint back
            start = time.perf_counter()
            assert load(*given) is not None
            timed["read"] = time.perf_counter() - start
            raise Stop

        runs.load_checkpoint = load_and_stop
        try:
            module.train_run(args, run)
        except Stop:
            pass
        finally:
            runs.load_checkpoint = load
    intervals = args.total_timesteps // args.eval_every
    print(f"| {name} | {timed['step']} | {checkpoint / 1e6:.1f} MB | {replay / 1e6:.2f} MB | "
          f"{replay * intervals / 1e6:.1f} MB ({intervals} intervals) | {timed['write']:.2f} s | "
          f"{timed['read']:.2f} s | {train:.0f} s |")


def measure_mario():
    import mario
    args = mario.Args()
    for curve in ("position", "curiosity"):
        model = mario.ActorCritic(curve == "curiosity").share_memory()
        adam = mario.shared_adam_state(model)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            runs.save_checkpoint(tmp, args.eval_every, {"model": model}, {}, adam=adam, counter=0,
                                   seconds=0.0)
            write = time.perf_counter() - start
            size = (Path(tmp) / "checkpoint.pt").stat().st_size
            start = time.perf_counter()
            runs.load_checkpoint(tmp, {"model": model}, {})
            read = time.perf_counter() - start
        print(f"| mario ({curve}) | every {args.eval_every} | {size / 1e6:.1f} MB | none | none | "
              f"{write:.2f} s | {read:.2f} s | |")


if __name__ == "__main__":
    names = sys.argv[1:] or ["reacher", "mover", "flappy"]
    print("| script | checkpoint at step | checkpoint.pt | replay file of one interval | replay at the end "
          "of a default run | write | read back | training before it |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        if name == "mario":
            measure_mario()
        else:
            measure_rl(name)
