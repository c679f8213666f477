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
import runner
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
    model = mover.load_model(theta["model"])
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


@pytest.mark.slow
def test_cli_bad_values_and_demo_file(repo_root, tmp_path):
    out = subprocess.run(
        [sys.executable, "mover.py", "--rewards", "sparse"],
        cwd=repo_root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "'sparse'" in out.stderr
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.zeros((2, 5, 7)))
    out = subprocess.run(
        [sys.executable, "mover.py", "--demos", str(bad), "--run-dir", str(tmp_path)],
        cwd=repo_root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1 and "needs 12" in out.stderr and "Traceback" not in out.stderr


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
def test_end_to_end_tiny_run(repo_root, tmp_path):
    argv = ["--run-dir", str(tmp_path), "--total-timesteps", "600", "--learning-starts", "200",
            "--eval-every", "300", "--eval-episodes", "2", "--n-demos", "20", "--model-epochs", "1",
            "--workers", "2", "--episode-len", "200"]
    out = subprocess.run([sys.executable, "mover.py", *argv, "--gif"], cwd=repo_root, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    exp = tmp_path / "mover"
    for name in mover.CURVES:
        metrics = runner.read_metrics(exp / name / "seed1" / "metrics.csv")
        assert (
            metrics["step"].tolist() == [300, 600]
            and ((metrics["score"] >= 0) & (metrics["score"] <= 1)).all()
        )
        assert np.isfinite(metrics["critic_loss"]).all() and np.isfinite(metrics["reward_mean"]).all()
        frames, size = gif_frames(exp / name / "seed1" / "policy.gif")  # 3 episodes: a frame a step, and
        assert 3 <= frames <= 3 * 201 and size == (200, 200)  # each one's start
    assert (exp / "figure.png").stat().st_size > 10_000 and "next position" in (
        exp / "summary.md"
    ).read_text()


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
def test_a_stopped_run_resumes_to_the_same_metrics(tmp_path, assert_resumes_identically):
    args = replace(mover.Args(), total_timesteps=900, learning_starts=200, eval_every=300, eval_episodes=1,
                   episode_len=120)
    assert_resumes_identically(mover.train_run, args, "dense", tmp_path)


def test_the_smoke_preset_runs_every_curve_end_to_end(smoke_run):
    exp, curves = smoke_run(mover)
    for metrics in curves.values():
        assert len(metrics["step"]) == 2 and ((metrics["score"] >= 0) & (metrics["score"] <= 1)).all()
    assert "| proposed, next state (10)" in (exp / "reward_analysis.md").read_text()
    assert "| dense (9) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000
