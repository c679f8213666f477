"""Where the time of a DDPG or DQN run goes, per script, on this machine, one process, one thread.

    python benchmarks/speed.py [reacher mover flappy] [--steps N] [--device cpu]

For each script, one after another, with its default Args:
  1. the environment alone: steps/s with random actions (the env as make_env builds it, no reward model);
  2. the learning updates alone: the script's networks, batch size and update rate on random data
     (DDPG: critic, actor and both target updates each step; DQN: one update every train_frequency
     steps), and the bound they put on the loop: 1 / (1 / env + updates per step / updates per second);
  3. the RL loop end to end: train_run for one evaluation interval of the script (--steps: its
     eval_every), learning from step 200, then its evaluation, as every interval of a real run, with
     the hand-crafted reward and with the proposed reward (its internal model from runs/cache/<script>,
     trained first if missing);
and the ratios: end to end / bound, proposed / hand-crafted. Mario has its own benchmark,
benchmarks/mario_speed.py. Timings are for the machine at the time: run it on an idle machine.
"""

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import plots  # noqa: E402
import runs  # noqa: E402

HAND_CRAFTED = {"reacher": "dense", "mover": "dense", "flappy": "game"}


def rate(fn, seconds):
    """Calls of fn per second over `seconds` (after one warm-up call)."""
    fn()
    n = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - start)


def env_rate(module, args, seconds):
    env = module.make_env(args)
    env.reset(seed=0)
    env.action_space.seed(0)

    def step():
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()

    return rate(step, seconds)


def ddpg_update(module, args, obs_dim, act_dim, device, form="default"):
    """One DDPG update of reacher.py's / mover.py's train_run, as update(batch), and its networks. form:
    the scripts' own code, "default" (torch's default Adam, a loop of lerp_) or "fused" (their --fast);
    for benchmarks/update_variants.py also "foreach" (Adam's foreach form, one _foreach_lerp_ a network)
    and "compiled" (torch.compile of the two losses and of the two fused Adam steps)."""
    torch.manual_seed(0)
    actor = module.Actor(obs_dim, act_dim).to(device)
    critic = module.Critic(obs_dim, act_dim).to(device)
    actor_target = module.Actor(obs_dim, act_dim).to(device)
    critic_target = module.Critic(obs_dim, act_dim).to(device)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    kind = {"default": {}, "foreach": {"foreach": True}}.get(form, {"fused": True})
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, **kind)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, **kind)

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
            for net, target in ((actor, actor_target), (critic, critic_target)):
                if form == "foreach":
                    torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), args.tau)
                else:
                    for p, tp in zip(net.parameters(), target.parameters()):
                        tp.lerp_(p, args.tau)
            actor(batch[0][:1])  # the loop also picks one action a step

    return update, [actor, critic, actor_target, critic_target]


def ddpg_update_rate(module, args, seconds, device):
    """One DDPG update of reacher.py's / mover.py's train_run on a replay of random transitions."""
    env = module.make_env(args)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    update, _ = ddpg_update(module, args, obs_dim, act_dim, device, "fused" if args.job.fast else "default")
    rb = module.ReplayBuffer(10_000, obs_dim, act_dim)
    rng = np.random.default_rng(0)
    for _ in range(10_000):
        rb.add(rng.standard_normal(obs_dim), rng.standard_normal(obs_dim), rng.uniform(-1, 1, act_dim),
               rng.standard_normal(), 0.0)

    def step():
        update(rb.sample(args.batch_size, rng, device))

    return rate(step, seconds), 1.0


def dqn_update(module, args, device, bfloat16=False):
    """One DQN update of flappy.py's train_run, as update(batch), and its Q-network: q_networks' (foreach
    Adam, or with --fast channels-last weights and fused Adam); bfloat16: under torch.autocast, for
    benchmarks/update_variants.py."""
    torch.manual_seed(0)
    q_network, target_network, optimizer = module.q_networks(args, device)

    def update(batch):
        b_obs, b_act, b_rew, b_next, b_done = batch
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bfloat16):
            with torch.no_grad():
                target = b_rew + args.gamma * (1 - b_done) * target_network(b_next).float().max(1).values
            q = q_network(b_obs).float().gather(1, b_act[:, None])[:, 0]
        loss = F.mse_loss(q, target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return update, [q_network]


def dqn_update_rate(module, args, seconds, device):
    """One DQN update of flappy.py's train_run on a replay of random frames."""
    update, _ = dqn_update(module, args, device)
    rb = module.FrameReplay(5_000)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (module.STACK, module.OBS_SIZE, module.OBS_SIZE), dtype=np.uint8)
    rb.start(frames)
    for _ in range(4_999):
        rb.add(int(rng.integers(2)), 0.1, frames, False)

    def step():
        update(rb.sample(args.batch_size, rng, device))

    return rate(step, seconds), 1.0 / args.train_frequency


def proposed_run(name, module, args, cache):
    """The proposed curve's fields of runs.Run: its internal model from the cache (trained if missing)."""
    if name == "reacher":
        return module.calibrated(args, module.train_models(args, cache, {"proposed"}))["proposed"]
    if name == "mover":
        return module.train_models(args, cache, {"proposed"})["proposed"]
    demos, key = module.expert_data(args, cache)
    return module.train_models(args, cache, demos, key, {"proposed"})["proposed"]


def end_to_end(module, args, run):
    """steps/s of train_run, from its own timing.csv (the wall clock of the loop, evaluation included)."""
    start = time.perf_counter()
    module.train_run(args, run)
    wall = time.perf_counter() - start
    return plots.read_metrics(Path(run.out) / "timing.csv")["sps"][-1], wall


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scripts", nargs="*", help="reacher, mover, flappy (default: all three)")
    parser.add_argument("--steps", type=int, default=None, help="steps of each end-to-end run (default: "
                        "the script's eval_every)")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds of each rate")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--fast", action="store_true", help="the scripts' --fast (fused Adam; ATen's LSTM, "
                        "channels-last Q-network)")
    opts = parser.parse_args()
    unknown = set(opts.scripts) - set(HAND_CRAFTED)
    if unknown:
        parser.error(f"unknown script(s) {sorted(unknown)}: choose from reacher, mover, flappy")
    if opts.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device here (skipped)")
    print("| script | env alone, steps/s | updates/s | update bound, steps/s | end to end, hand-crafted | "
          "end to end, proposed | hand-crafted / bound | proposed / hand-crafted |")
    print("|---|---|---|---|---|---|---|---|")
    for name in opts.scripts or ["reacher", "mover", "flappy"]:
        module = __import__(name)
        torch.set_num_threads(1)  # as in a run: one core each
        steps = opts.steps or module.Args().eval_every
        args = replace(module.Args(), total_timesteps=steps, eval_every=steps, learning_starts=200,
                       job=runs.RunOptions(device=opts.device, fast=opts.fast))
        env = env_rate(module, args, opts.seconds)
        measure = dqn_update_rate if name == "flappy" else ddpg_update_rate
        updates, per_step = measure(module, args, opts.seconds, torch.device(opts.device))
        bound = 1.0 / (1.0 / env + per_step / updates)
        proposed_fields = proposed_run(name, module, args, Path("runs") / "cache" / name)
        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as tmp:
            hand, _ = end_to_end(module, args, runs.Run(HAND_CRAFTED[name], 1, f"{tmp}/hand"))
            proposed, _ = end_to_end(module, args, runs.Run("proposed", 1, f"{tmp}/proposed",
                                                              **proposed_fields))
        print(f"| {name} | {env:.0f} | {updates:.0f} | {bound:.0f} | {hand:.0f} | {proposed:.0f} | "
              f"{hand / bound:.2f} | {proposed / hand:.2f} |", flush=True)


if __name__ == "__main__":
    main()
