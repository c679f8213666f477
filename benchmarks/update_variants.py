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
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import flappy  # noqa: E402
import mover  # noqa: E402
import reacher  # noqa: E402

STEPS = 50  # updates compared bit for bit


def rate(update, batches, seconds):
    """Updates per second over `seconds`."""
    n = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        update(batches[n % len(batches)])
        n += 1
    return n / (time.perf_counter() - start)


def ddpg(module, form):
    """(update, batches, nets): one DDPG update of the script's train_run in the given form."""
    args = module.Args()
    env = module.make_env(args)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    torch.manual_seed(0)
    actor = module.Actor(obs_dim, act_dim)
    critic = module.Critic(obs_dim, act_dim)
    actor_target = module.Actor(obs_dim, act_dim)
    critic_target = module.Critic(obs_dim, act_dim)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    kind = {"default": {}, "foreach": {"foreach": True}}.get(form, {"fused": True})
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, **kind)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, **kind)
    pairs = ((actor, actor_target), (critic, critic_target))

    def critic_loss_of(b_obs, b_act, b_rew, b_next, b_done):
        with torch.no_grad():
            next_q = critic_target(b_next, actor_target(b_next)).view(-1)
            target_q = b_rew + args.gamma * (1 - b_done) * next_q
        return F.mse_loss(critic(b_obs, b_act).view(-1), target_q)

    def actor_loss_of(b_obs):
        return -critic(b_obs, actor(b_obs)).mean()

    critic_step = critic_opt.step
    actor_step = actor_opt.step
    if form == "compiled":
        critic_loss_of = torch.compile(critic_loss_of)
        actor_loss_of = torch.compile(actor_loss_of)
        critic_step = torch.compile(critic_opt.step)
        actor_step = torch.compile(actor_opt.step)

    def update(batch):
        critic_loss = critic_loss_of(*batch)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_step()
        actor_loss = actor_loss_of(batch[0])
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_step()
        with torch.no_grad():
            for net, target in pairs:
                if form == "default":
                    for p, tp in zip(net.parameters(), target.parameters()):
                        tp.lerp_(p, args.tau)
                else:
                    torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), args.tau)
            actor(batch[0][:1])  # the loop also picks one action a step

    generator = torch.Generator().manual_seed(1)

    def random(*shape):
        return torch.randn(*shape, generator=generator)

    n = args.batch_size
    batches = [(random(n, obs_dim), random(n, act_dim).tanh(), random(n), random(n, obs_dim), torch.zeros(n))
               for _ in range(STEPS)]
    return update, batches, [actor, critic, actor_target, critic_target]


def dqn(form):
    """(update, batches, nets): one DQN update of flappy.py's train_run in the given form."""
    args = flappy.Args(fast=form != "default")
    torch.manual_seed(0)
    q_network, target_network, optimizer = flappy.q_networks(args, "cpu")

    def update(batch):
        b_obs, b_act, b_rew, b_next, b_done = batch
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=form == "bfloat16"):
            with torch.no_grad():
                target = b_rew + args.gamma * (1 - b_done) * target_network(b_next).float().max(1).values
            q = q_network(b_obs).float().gather(1, b_act[:, None])[:, 0]
        loss = F.mse_loss(q, target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    generator = torch.Generator().manual_seed(1)
    n = args.batch_size
    shape = (n, flappy.STACK, flappy.OBS_SIZE, flappy.OBS_SIZE)
    batches = [(torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator),
                torch.randint(0, 2, (n,), generator=generator), torch.randn(n, generator=generator),
                torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator), torch.zeros(n))
               for _ in range(4)]
    return update, batches, [q_network]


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
        per_second = rate(update, batches, opts.seconds)
        reference.setdefault(name, after)  # the default form comes first
        if torch.equal(after, reference[name]):
            bits = "the default's, bit for bit"
        else:
            bits = f"differ by up to {float((after - reference[name]).abs().max()):.1e}"
        note = f" (the first {STEPS}, compiling, took {first:.0f} s)" if form == "compiled" else ""
        print(f"| {name} | {form} | {per_second:.0f}{note} | {bits} |", flush=True)

if __name__ == "__main__":
    main()
