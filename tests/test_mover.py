import os
import subprocess
import sys
from dataclasses import replace
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common
import torch
import plots
import runs
from conftest import gif_frames
import mover


def drive(env, command, steps=200):
    """Step towards a fixed arena point until the episode ends."""
    action = np.asarray(command, np.float32) / (mover.ARENA / 2) - 1
    for _ in range(steps):
        obs, _, done, _, info = env.step(action)
        if done:
            return obs, info
    return obs, info


def padded(episodes):
    """Episodes of unequal length as a demo file holds them: zero-padded states and their lengths."""
    return common.pad_episodes(episodes), np.array([len(e) for e in episodes])


def test_env_passes_check_env_and_renders():
    env = gym.make("InternalModelMover-v0").unwrapped
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert (
        obs.shape == (12,)
        and np.allclose(obs[8:10], obs[0:2] - obs[4:6])
        and np.allclose(obs[10:12], obs[0:2] - obs[6:8])
    )
    img = env.render()
    assert img.shape == (200, 200, 3) and (img != 255).any()


def test_placements_never_overlap():
    env = mover.MoverEnv()
    for seed in range(200):
        env.reset(seed=seed)
        agent = np.array(env.body.position)
        assert np.linalg.norm(agent - env.obstacle) > mover.OBSTACLE_R + mover.AGENT_R
        assert np.linalg.norm(env.target - env.obstacle) > mover.OBSTACLE_R + mover.TARGET_R
        assert np.linalg.norm(agent - env.target) > mover.TARGET_R + mover.AGENT_R


def test_collision_and_success_are_detected():
    env = mover.MoverEnv()
    env.reset(seed=3)
    _, info = drive(env, env.obstacle)
    assert info["collision"] and not info["success"]
    assert np.linalg.norm(np.array(env.body.position) - env.obstacle) < mover.OBSTACLE_R + mover.AGENT_R + 2.5
    for seed in range(20):  # a straight line that misses the obstacle reaches the target
        env.reset(seed=seed)
        p, d = np.array(env.body.position), env.target - np.array(env.body.position)
        t = np.clip((env.obstacle - p) @ d / (d @ d), 0, 1)
        if np.linalg.norm(p + t * d - env.obstacle) > mover.OBSTACLE_R + 5:
            _, info = drive(env, env.target)
            assert info["success"] and not info["collision"]
            assert (
                np.linalg.norm(np.array(env.body.position) - env.target)
                < mover.TARGET_R + mover.AGENT_R + 2.5
            )


def test_with_the_stay_end_arriving_pays_the_dense_reward_more_than_hovering_beside_the_target():
    """One step from the target (the demonstrator's path), the discounted return of arriving against that of
    standing still there to the time limit, as the replay's (reward, done) make DDPG's targets: with the
    paper's terminal end standing still pays more (the hovering every curve learnt), with `stay` arriving."""
    def discounted(args, env, command):
        steps = []
        for _ in range(args.episode_len):
            _, reward, terminated, truncated, info = env.step(command())
            steps.append(mover.replayed(args, reward, terminated, info))
            if terminated or truncated:
                break
        value = 0.0
        for reward, done in reversed(steps):
            value = reward + args.gamma * (1 - done) * value
        return value

    for seed in range(5):
        values = {}
        for end in ("terminal", "stay"):
            args = replace(mover.Args(), target_end=end)
            returns = []
            for arrive in (True, False):
                env = gym.make("InternalModelMover-v0", max_episode_steps=args.episode_len)
                env.reset(seed=seed)
                demonstrator = mover.HumanLikeDemonstrator(env.unwrapped, np.random.default_rng(seed))
                while env.unwrapped._info()["distance"] > (mover.TARGET_R + mover.AGENT_R + 2) / mover.ARENA:
                    env.step(demonstrator())
                here = env.unwrapped.body.position
                aim = env.unwrapped.target if arrive else np.array(here)
                returns.append(discounted(args, env, lambda: (aim / (mover.ARENA / 2) - 1).astype(np.float32)))
            values[end] = returns
        assert values["terminal"][1] > values["terminal"][0], (seed, values)
        assert values["stay"][0] > values["stay"][1], (seed, values)
    paper = runs.cli(mover.Args, mover.PRESETS, mover.__doc__, ["--preset", "paper"])
    assert paper.target_end == "terminal" and mover.Args().target_end == "stay"  # the paper's end, reachable


def test_a_demos_file_is_described_by_its_arrivals(tmp_path, capsys):
    """--demos: the file's episodes that end at the target are counted from their states alone, as the
    generated demonstrations' are (random play's never arrive)."""
    (states, lengths), outcomes = mover.generate_demos(replace(mover.Args(), n_demos=8), seed=7)
    random = mover.random_play(mover.Args(), 4, seed=3)
    episodes = [s[:n] for s, n in zip(states, lengths)] + random
    states_padded, lengths = padded(episodes)
    common.save_npz(tmp_path / "mine.npz", states=states_padded, lengths=lengths)
    mover.expert_data(replace(mover.Args(), demos=str(tmp_path / "mine.npz")), tmp_path)
    assert outcomes.all() and "12 episodes, 66.7% reach the target" in capsys.readouterr().out


def test_walls_stop_the_agent():
    env = mover.MoverEnv()
    env.reset(seed=5)
    env.target, env.obstacle = np.array([500.0, 500.0]), np.array([-500.0, -500.0])  # out of the way
    for _ in range(100):
        obs, *_ = env.step(np.array([-1.0, -1.0]))
    assert (np.array(env.body.position) > 0.5).all()  # stopped by the wall segments, not passed through


def demonstrate(env, rng, seed, steps=500):
    env.reset(seed=seed)
    demonstrator = mover.HumanLikeDemonstrator(env, rng)
    path = []
    for _ in range(steps):
        *_, done, _, info = env.step(demonstrator())
        path.append(np.array(env.body.position))
        if done:
            break
    return info, np.array(path)


def test_demonstrator_succeeds_along_varied_paths():
    env, rng = mover.MoverEnv(), np.random.default_rng(0)
    results = [demonstrate(env, rng, seed)[0] for seed in range(100)]
    assert np.mean([r["success"] for r in results]) >= 0.97
    assert not any(r["collision"] for r in results)
    a = demonstrate(env, np.random.default_rng(1), 7)[1]
    b = demonstrate(env, np.random.default_rng(2), 7)[1]  # same placement, another "person"
    n = min(len(a), len(b))
    assert len(a) != len(b) or np.abs(a[:n] - b[:n]).max() > 2.0


def test_recorder_saves_a_valid_demo_file_from_synthetic_mouse_events(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = tmp_path / "recorded.npz"
    recorder = mover.DemoRecorder(path, mover.Args(), figure=plt.figure(), seed=40)
    rng = np.random.default_rng(0)
    for _ in range(2):  # two episodes guided by synthetic pointer events
        guide, episodes = mover.HumanLikeDemonstrator(recorder.env, rng), len(recorder.episodes)
        while len(recorder.episodes) == episodes:
            x, y = (guide() + 1) * mover.ARENA / 2
            recorder.on_move(SimpleNamespace(inaxes=recorder.ax, xdata=x, ydata=y))
            recorder.tick()
    episodes = common.load_demos(path, dim=12)
    assert len(episodes) == 2 and all(len(e) > 10 for e in episodes)
    # continued, not lost
    assert len(mover.DemoRecorder(path, mover.Args(), figure=plt.figure()).episodes) == 2
    assert all(
        np.linalg.norm(e[-1, 8:10]) < (mover.TARGET_R + mover.AGENT_R + 2.5) / mover.ARENA for e in episodes
    )


@pytest.mark.slow
def test_position_model_reward_ranks_expert_above_random(tmp_path):
    args = replace(mover.Args(), n_demos=200, model_epochs=5)
    (theta,) = mover.train_models(args, tmp_path, {"proposed_pos"}).values()
    model = mover.load_model(theta["model_file"])
    env = mover.ShapedReward(mover.MoverEnv(), "proposed_pos", args, model, sigma=theta["sigma"])
    rng = np.random.default_rng(0)

    def rewards(policy):
        out = []
        for seed in range(60_000, 60_010):  # held out: demos use seeds from 12345
            env.reset(seed=seed)
            demonstrator = mover.HumanLikeDemonstrator(env.unwrapped, rng)
            for _ in range(40):
                _, reward, done, *_ = env.step(policy(demonstrator))
                out.append(reward)
                if done:
                    break
        return np.array(out)

    r_expert = rewards(lambda d: d())
    r_random = rewards(lambda d: rng.uniform(-1, 1, 2).astype(np.float32))
    assert r_expert.mean() > r_random.mean() + 0.1  # Gaussian rewards lie in (0, 1]
    assert (r_expert[:, None] > r_random[None, :]).mean() > 0.75


def test_cli_bad_values_and_demo_file(command, tmp_path):
    code, err = command(mover, "--rewards", "sparse")
    assert code == 2 and "'sparse'" in err
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.zeros((2, 5, 7)))
    code, err = command(mover, "--demos", bad, "--run-dir", tmp_path)
    assert code == 1 and "needs 12" in err and "Traceback" not in err


@pytest.mark.slow
def test_the_recorder_without_a_window_says_so_in_one_line_and_writes_nothing(repo_root, tmp_path):
    path = tmp_path / "recorded.npz"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    for backend in ("TkAgg", "Agg"):  # a window asked for with no display to open it; a file-only backend
        out = subprocess.run([sys.executable, "mover.py", "--record-demos", str(path)], cwd=repo_root,
                             env=dict(env, MPLBACKEND=backend), capture_output=True, text=True, timeout=120)
        assert out.returncode == 1 and "--record-demos needs a window" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr and not path.exists()


@pytest.mark.slow
def test_contrast_reward_ranks_expert_above_random_and_pays_doing_nothing_little(tmp_path):
    """theta (demonstrator) against theta_0 (random commands), the default input: fresh demonstrator
    transitions rank above random ones, and doing nothing earns little of what the expert earns."""
    args = replace(mover.Args(), n_demos=200, model_epochs=3, rewards=("contrast",))
    models = mover.train_models(args, tmp_path, {"contrast"})
    rewards = mover.analyse_rewards(args, models, tmp_path, episodes=10)
    expert, random_play, still = rewards["contrast, as trained: k(e) - k(e_0)"]
    print(
        f"contrast: expert {expert.mean():.3f}, random median {np.median(random_play):.3f}, still "
        f"{still.mean():.4f}"
    )
    assert common.auc(expert, random_play) > 0.7  # chance: 0.5
    # the paper's reward (10) pays doing nothing about half of what the expert earns (docs/mover.md)
    assert still.mean() < 0.2 * expert.mean()
    # the same reward as a picture: over a grid of commands, the demonstrator's scores in the upper half
    maps = mover.reward_maps(args, models, tmp_path)
    ranks = [np.mean(r <= e) for r, _, e in zip(*maps["contrast, as trained: k(e) - k(e_0)"])]
    print("contrast: the demonstrator's command pays at least as much as", ranks, "of the grid")
    assert np.median(ranks) >= 0.5 and (tmp_path / "reward_maps.png").stat().st_size > 10_000


@pytest.mark.slow
def test_a_stopped_gaifo_run_resumes_to_the_same_metrics_through_its_absorbing_states(
        tmp_path, assert_resumes_identically, monkeypatch):
    """GAIfO's D, its Adam and the expert batches it drew come back with the rest; the run's collisions
    led to the absorbing state (DAC), and its metrics.csv holds D's accuracy on expert and agent."""
    args = replace(mover.Args(), total_timesteps=900, learning_starts=200, eval_every=300, eval_episodes=1,
                   episode_len=120)
    states, lengths = padded(demonstrations(5, 1))
    common.save_npz(tmp_path / "demos.npz", states=states, lengths=lengths)
    absorbed = []
    step = common.AbsorbingState.step

    def counted(self, action):
        out = step(self, action)
        absorbed.append(not out[0].any())
        return out

    monkeypatch.setattr(common.AbsorbingState, "step", counted)
    assert_resumes_identically(mover.train_curve, args, "gaifo", tmp_path, demos=str(tmp_path / "demos.npz"))
    assert sum(absorbed) >= 2  # each end: (s_T-1, s_a) and (s_a, s_a)
    metrics = plots.read_metrics(tmp_path / "whole" / "metrics.csv")
    accuracy = np.concatenate([metrics["d_expert_acc"][1:], metrics["d_agent_acc"][1:]])
    assert ((accuracy >= 0) & (accuracy <= 1)).all()  # the first row: before D's first step (nan)


@pytest.mark.slow
def test_a_stopped_run_resumes_to_the_same_metrics(tmp_path, assert_resumes_identically):
    args = replace(mover.Args(), total_timesteps=900, learning_starts=200, eval_every=300, eval_episodes=1,
                   episode_len=120)
    assert_resumes_identically(mover.train_run, args, "dense", tmp_path)


def test_the_smoke_preset_runs_the_papers_curve_beside_the_hand_crafted_one(smoke_run):
    """The quick suite's run of the script, end to end (every curve: the slow suite's test below)."""
    exp, curves = smoke_run(mover, ("dense", "proposed"))
    for metrics in curves.values():
        assert len(metrics["step"]) == 2 and ((metrics["score"] >= 0) & (metrics["score"] <= 1)).all()
    assert "| proposed, next state (10)" in (exp / "reward_analysis.md").read_text()
    assert "| dense (9) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000


@pytest.mark.slow
def test_the_smoke_preset_runs_every_curve_end_to_end(smoke_run):
    """Every curve, two workers and GIFs."""
    exp, curves = smoke_run(mover, workers=2, gif=True)
    for name, metrics in curves.items():
        assert len(metrics["step"]) == 2 and ((metrics["score"] >= 0) & (metrics["score"] <= 1)).all()
        if name != "bco":  # BCO clones, it has no critic and no reward; DDPG learns from the smoke's step 150
            learnt = metrics["step"] > mover.PRESETS["smoke"]["learning_starts"]
            assert np.isfinite(metrics["critic_loss"][learnt]).all() and np.isfinite(metrics["reward_mean"]).all()
        frames, size = gif_frames(exp / name / "seed1" / "policy.gif")  # 3 episodes: a frame a step, and
        assert 3 <= frames <= 3 * 101 and size == (200, 200)  # each one's start
    assert "next position" in (exp / "summary.md").read_text()
    assert "| proposed, next state (10)" in (exp / "reward_analysis.md").read_text()
    assert "| dense (9) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000


def transitions(episodes):
    """(s_t, s_{t+1}) of every step of these episodes, as two arrays."""
    return np.concatenate([s[:-1] for s in episodes]), np.concatenate([s[1:] for s in episodes])


def demonstrations(n, seed):
    (states, lengths), _ = mover.generate_demos(replace(mover.Args(), n_demos=n), seed=seed)
    return [s[:m] for s, m in zip(states, lengths)]


def test_no_state_of_the_arena_is_all_zero_so_the_absorbing_state_is_none_of_them():
    """GAIfO's absorbing state (common.AbsorbingState) is the all-zero state: no real one is, for the
    obstacle's place is always in 0.3-0.7 of the arena (the demonstrator's states and random play's)."""
    args = mover.Args()
    states = np.concatenate([*mover.random_play(args, 20, seed=1), *demonstrations(5, 3)])
    assert (states[:, 6:8] >= 0.3).all() and (states[:, 6:8] <= 0.7).all()


@pytest.mark.slow
def test_gaifo_discriminator_tells_expert_from_random_transitions_it_never_saw(tmp_path):
    """D, trained as a GAIfO run trains it against the agent's early (random) play, pays fresh
    demonstrator transitions more than fresh random ones: nearly always with the penalty weight of the
    runs (benchmarks/gaifo_penalty.py chose none), barely with DAC's weight, 10."""
    args = mover.Args()
    demos = tmp_path / "demos.npz"
    states, lengths = padded(demonstrations(100, 1))
    common.save_npz(demos, states=states, lengths=lengths)
    agent = [torch.as_tensor(v) for v in transitions(mover.random_play(args, 100, seed=1))]
    expert = transitions(demonstrations(10, 777))
    random_play = transitions(mover.random_play(args, 10, seed=888))
    auc = {}
    for gp_weight in (args.gaifo_gp, 10.0):
        common.seed_everything(0)
        run = runs.Run("gaifo", 1, str(tmp_path), demo_file=str(demos))
        gaifo = mover.gaifo_for(replace(args, gaifo_gp=gp_weight), run, "cpu")
        rng = np.random.default_rng(0)
        for _ in range(1500):
            idx = rng.integers(0, len(agent[0]), 64)
            gaifo.update((agent[0][idx], agent[1][idx]), rng)
        auc[gp_weight] = common.auc(*[gaifo.reward(*t).numpy() for t in (expert, random_play)])
    print(f"GAIfO: AUC expert > random, by the penalty's weight: {auc}")
    assert auc[args.gaifo_gp] > 0.95 and auc[10.0] < 0.8  # chance: 0.5; here 0.998 and 0.55


def test_bco_inverse_model_recovers_the_direction_of_fresh_random_commands():
    """Commands far from the agent show only in their direction (it moves at top speed): M must
    find that direction, from the agent's position to the command."""
    args = replace(mover.Args(), episode_len=100)
    env = mover.MoverEnv()

    def play(episodes, seed):
        rng = np.random.default_rng(seed)
        obs, next_obs, commands = [], [], []
        for i in range(episodes):
            state, _ = env.reset(seed=seed + i)
            for _ in range(args.episode_len):
                commands.append(rng.uniform(-1, 1, 2).astype(np.float32))
                obs.append(state)
                state, _, done, _, _ = env.step(commands[-1])
                next_obs.append(state)
                if done:
                    break
        return np.stack(obs), np.stack(next_obs), np.stack(commands)

    obs, next_obs, commands = play(60, 1)
    inverse = mover.InverseModel(obs.mean(0), obs.std(0) + 1e-6)
    common.fit(inverse, np.concatenate([obs, next_obs], 1), commands, 10)
    obs, next_obs, commands = play(10, 999)
    with torch.no_grad():
        got = inverse(torch.as_tensor(np.concatenate([obs, next_obs], 1))).numpy()
    position = 2 * obs[:, :2] - 1  # the agent's position in command units

    def angle(v):
        return np.arctan2(v[:, 1], v[:, 0])

    error = np.degrees(np.abs(np.angle(np.exp(1j * (angle(got - position) - angle(commands - position))))))
    print(f"BCO inverse model: median direction error {np.median(error):.1f} degrees")
    assert np.median(error) < 15  # a model that guesses: 90


@pytest.mark.slow
def test_bco_clones_a_policy_that_beats_random_play(tmp_path):
    args = replace(mover.Args(), total_timesteps=6000, eval_every=2000, eval_episodes=20)
    states, lengths = padded(demonstrations(200, 1))
    common.save_npz(tmp_path / "demos.npz", states=states, lengths=lengths)
    mover.train_curve(args, runs.Run("bco", 1, str(tmp_path / "bco"), demo_file=str(tmp_path / "demos.npz")))
    metrics = plots.read_metrics(tmp_path / "bco" / "metrics.csv")
    rng = np.random.default_rng(0)

    def random_policy(obs):
        return torch.as_tensor(rng.uniform(-1, 1, (len(obs), 2)))

    random_score, random_steps, _ = mover.evaluate(random_policy, args, "cpu")
    print(f"BCO: success rate {metrics['score'][-1]:.2f}, steps {metrics['steps_to_target'][-1]:.0f}; uniformly "
          f"random commands {random_score:.2f}, {random_steps:.0f}")
    assert len(metrics["score"]) == 3 and metrics["score"][-1] >= random_score + 0.1  # 0.25 against 0.05
