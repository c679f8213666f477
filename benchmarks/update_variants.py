"""The learning update alone, in the forms torch offers, on this machine, one process, one thread.

    python benchmarks/update_variants.py [--seconds S] [--no-compile]

DDPG, with reacher.py's (400-300) and mover.py's (64-64) networks at their batch sizes: the scripts'
code (torch's default Adam, one tensor at a time, and a loop of lerp_ for the target networks), Adam's
foreach form with one _foreach_lerp_ a network, fused Adam (the scripts' --fast), and torch.compile of
the two losses and the two Adam steps (fused). DQN, with flappy.py's Q-network at batch 32: its code
(foreach Adam), channels-last weights with fused Adam (--fast), and the same under bfloat16 autocast.
For each form: updates per second, and whether 50 updates from the same weights on the same batches
end on the default form's weights bit for bit (else the largest difference). Random data: this is the
bound an RL loop can reach, not a run. Timings are for the machine at the time: run it on an idle
machine.
"""

import argparse
import sys
import time
from functools import partial
from itertools import cycle
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import flappy  # noqa: E402
import mover  # noqa: E402
import reacher  # noqa: E402
import runs  # noqa: E402
from speed import ddpg_update, dqn_update, rate  # noqa: E402  (benchmarks/speed.py, beside this file)

STEPS = 50  # updates compared bit for bit
CPU = torch.device("cpu")


def ddpg(module, form):
    """(update, batches, nets): benchmarks/speed.py's DDPG update in the given form, on random batches."""
    args = module.Args()
    env = module.make_env(args)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    update, nets = ddpg_update(module, args, obs_dim, act_dim, CPU, form)
    generator = torch.Generator().manual_seed(1)

    def random(*shape):
        return torch.randn(*shape, generator=generator)

    n = args.batch_size
    batches = [(random(n, obs_dim), random(n, act_dim).tanh(), random(n), random(n, obs_dim), torch.zeros(n))
               for _ in range(STEPS)]
    return update, batches, nets


def dqn(form):
    """(update, batches, nets): benchmarks/speed.py's DQN update in the given form, on random frames."""
    args = flappy.Args(job=runs.RunOptions(fast=form != "default"))
    update, nets = dqn_update(flappy, args, CPU, bfloat16=form == "bfloat16")
    generator = torch.Generator().manual_seed(1)
    n = args.batch_size
    shape = (n, flappy.STACK, flappy.OBS_SIZE, flappy.OBS_SIZE)
    batches = [(torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator),
                torch.randint(0, 2, (n,), generator=generator), torch.randn(n, generator=generator),
                torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator), torch.zeros(n))
               for _ in range(4)]
    return update, batches, nets


def weights(nets):
    return torch.cat([p.detach().flatten() for net in nets for p in net.parameters()])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds of each rate")
    parser.add_argument("--no-compile", action="store_true", help="leave out torch.compile (it needs a C++ "
                        "compiler and compiles for about half a minute)")
    opts = parser.parse_args()
    torch.set_num_threads(1)  # as in a run: one core each
    ddpg_forms = ["default", "foreach", "fused"] + ([] if opts.no_compile else ["compiled"])
    scripts = (("reacher", reacher), ("mover", mover))
    cases = [(name, form, partial(ddpg, module, form)) for name, module in scripts for form in ddpg_forms]
    cases += [("flappy", form, partial(dqn, form)) for form in ("default", "channels-last", "bfloat16")]
    print("| script | form | updates/s | weights after 50 updates |")
    print("|---|---|---|---|")
    reference = {}
    for name, form, build in cases:
        update, batches, nets = build()
        start = time.perf_counter()
        for i in range(STEPS):  # the updates compared, and the warm-up of the timing (compiling, if any)
            update(batches[i % len(batches)])
        first = time.perf_counter() - start
        after = weights(nets)
        batch = cycle(batches)
        per_second = rate(lambda: update(next(batch)), opts.seconds)
        reference.setdefault(name, after)  # the default form comes first
        if torch.equal(after, reference[name]):
            bits = "the default's, bit for bit"
        else:
            bits = f"differ by up to {float((after - reference[name]).abs().max()):.1e}"
        note = f" (the first {STEPS}, compiling, took {first:.0f} s)" if form == "compiled" else ""
        print(f"| {name} | {form} | {per_second:.0f}{note} | {bits} |", flush=True)


if __name__ == "__main__":
    main()
