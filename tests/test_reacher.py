import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common
import torch
import plots
import runs
import reacher
from conftest import gif_frames


def test_forward_kinematics_matches_link_lengths():
    rng = np.random.default_rng(0)
    for t1, t2 in rng.uniform(-np.pi, np.pi, (20, 2)):
        p2, pee = reacher.forward_kinematics(t1, t2)
        assert np.isclose(np.linalg.norm(p2), 0.1) and np.isclose(np.linalg.norm(pee - p2), 0.11)
    assert np.allclose(reacher.forward_kinematics(0.0, 0.0)[1], [0.21, 0.0])
    assert np.allclose(reacher.forward_kinematics(np.pi / 2, np.pi)[1], [0.0, -0.01])


def test_theta2_stays_within_its_limits_and_actions_are_clipped():
    env = reacher.ReacherEnv()
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        obs, *_ = env.step(np.array([0.0, 1.0]))
    assert obs[2] == pytest.approx(np.pi, abs=1e-6) and obs[4] == 0.0  # at the limit, no more motion
    a, b = reacher.ReacherEnv(), reacher.ReacherEnv()
    a.reset(seed=1), b.reset(seed=1)
    oa, *_ = a.step(np.array([5.0, -7.0]))
    ob, *_ = b.step(np.array([1.0, -1.0]))
    assert np.array_equal(oa, ob) and np.allclose(oa[3:5], [0.05, -0.05])


def test_env_passes_check_env_and_renders():
    env = gym.make("InternalModelReacher-v0").unwrapped
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8 and (img != 255).any()
    # targets are always reachable
    for seed in range(200):
        obs, _ = env.reset(seed=seed)
        assert 0.01 < np.linalg.norm(obs[5:7]) < 0.21


def test_expert_reaches_the_target():
    args = replace(reacher.Args(), n_demos=100)
    states, actions, final = reacher.generate_demos(args)
    assert (final < 0.005).mean() >= 0.98
    assert states.shape == (100, 401, 7) and actions.shape == (100, 400, 2)
    assert np.abs(actions).max() <= 1.0


@pytest.fixture(scope="module")
def small_models(tmp_path_factory):
    cache, out = tmp_path_factory.mktemp("cache"), {}
    # the position-only model needs 100 demos for a clear margin; the history model has one from 40 on
    for model_input, n_demos in (("position", 100), ("history", 40)):
        args = replace(reacher.Args(), n_demos=n_demos, model_epochs=10, model_input=model_input)
        out[model_input] = args, reacher.train_models(args, cache, {"proposed"})
    return out


def model_errors(args, name, model, policy, seeds, steps=60):
    """The model errors e that the ShapedReward wrapper sees along fresh episodes of `policy`."""
    env = reacher.ShapedReward(reacher.ReacherEnv(), name, args, model)
    errors = []
    for seed in seeds:
        env.reset(seed=seed)
        for _ in range(steps):
            *_, info = env.step(np.asarray(policy(env.unwrapped), np.float32))
            errors.append(info["model_error"])
    return np.array(errors)


def test_the_tanh_psi_returns_the_reward():
    e = np.array([0.0, 0.5, 100.0])
    assert np.allclose(reacher.tanh_reward(e, 10.0), [0.0, -10 * np.tanh(0.5), -10.0])  # saturates at -k
    assert np.allclose(reacher.tanh_reward(e, 1.0, c=0.5)[1], -np.tanh(1.0))


@pytest.mark.slow
@pytest.mark.parametrize("model_input", ["position", "history"])
def test_proposed_reward_ranks_expert_above_random(small_models, model_input):
    args, paths = small_models[model_input]
    model = reacher.load_model("proposed", paths["proposed"]["model_file"])
    c = reacher.calibrate("proposed", model, args, episodes=2)
    rng = np.random.default_rng(0)
    seeds = range(50_000, 50_020)  # held out: the demos use seeds from 12345 on
    r_expert = reacher.tanh_reward(
        model_errors(args, "proposed", model, lambda env: reacher.expert_action(env, 0.3), seeds), 10.0, c
    )
    r_random = reacher.tanh_reward(
        model_errors(args, "proposed", model, lambda env: rng.uniform(-1, 1, 2), seeds), 10.0, c
    )
    assert r_expert.mean() > r_random.mean() + 2.0  # rewards lie in [-10, 0]
    assert (r_expert[:, None] > r_random[None, :]).mean() > 0.75  # AUC of the ranking (chance: 0.5)


@pytest.mark.slow
def test_fast_gives_the_same_model_errors_to_float_rounding(small_models):
    """--fast runs the per-step reward's LSTM on ATen's kernel, not oneDNN's: the same errors, rounded
    otherwise (the figures' runs are without it)."""
    args, paths = small_models["history"]
    model = reacher.load_model("proposed", paths["proposed"]["model_file"])
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (200, 2))
    errors = []
    for fast in (False, True):
        steps = iter(actions)
        fast_args = replace(args, job=replace(args.job, fast=fast))
        errors.append(model_errors(fast_args, "proposed", model, lambda env: next(steps), [7], steps=200))
    assert np.allclose(errors[0], errors[1], rtol=1e-5, atol=1e-6) and errors[0].std() > 0
    assert reacher.torch.backends.mkldnn.enabled  # switched back after each step


def test_models_are_cached_and_a_changed_setting_retrains(tmp_path):
    args = replace(reacher.Args(), n_demos=5, model_epochs=1)
    def gm_file(args):
        return reacher.train_models(args, tmp_path, {"gm"})["gm"]["model_file"]

    first = gm_file(args)
    stamp = first.stat().st_mtime_ns
    assert gm_file(args) == first and first.stat().st_mtime_ns == stamp
    changed = gm_file(replace(args, model_epochs=2))
    assert changed != first and changed.exists()
    assert gm_file(replace(args, n_demos=6)) not in (first, changed)


def test_demo_file_without_actions_is_refused_for_bc(tmp_path):
    states = np.random.default_rng(0).uniform(-0.1, 0.1, (3, 10, 7)).astype(np.float32)
    common.save_npz(tmp_path / "demos.npz", states=states)
    args = replace(reacher.Args(), demos=str(tmp_path / "demos.npz"))
    with pytest.raises(common.DemoError, match="need them"):
        reacher.train_models(args, tmp_path, {"bc"})


def run_cli(*argv, cwd):
    return subprocess.run([sys.executable, "reacher.py", *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_cli_rejects_bad_values(command, tmp_path):
    for argv, message in ((["--rewards", "dense", "nope"], "'nope'"), (["--seeds", "x"], "--seeds"),
                          (["--total-timesteps", "0"], "at least 1"), (["--device", "tpu"], "--device")):
        code, err = command(reacher, *argv, "--run-dir", tmp_path)
        assert code == 2 and message in err and "Traceback" not in err


@pytest.mark.parametrize("bad, message", [
    (dict(total_timesteps=5), "--eval-every .2000. must be at most --total-timesteps .5."),
    (dict(seeds=(2 ** 32,)), "--seeds must be integers from 0 to 2.32 - 1"),
    (dict(seeds=(-1,)), "--seeds must be integers"),
    (dict(actor_lr=-1e-4), "--actor-lr must be positive"),
    (dict(tau=0.0), "--tau must be positive"),
    (dict(critic_lr=float("inf")), "--critic-lr must be a finite number, got inf"),
    (dict(ou_sigma=float("nan")), "--ou-sigma must be a finite number, got nan"),
    (dict(action_cost=float("nan")), "--action-cost must be a finite number"),
    (dict(expert_gain=float("nan")), "--expert-gain must be a finite number"),
    (dict(expert_gain=2.0), "--expert-gain must be in"),
    (dict(ou_sigma=-0.2), "--ou-sigma must be at least 0"),
    (dict(tau=5.0), "--tau must be at most 1"),
    (dict(job=runs.RunOptions(slurm=runs.Slurm(time=0))), "--slurm.time must be at least 1"),
    (dict(job=runs.RunOptions(slurm=runs.Slurm(parallel=0))), "--slurm.parallel must be at least 1"),
    (dict(job=runs.RunOptions(slurm=runs.Slurm(mem_gb=float("inf")))), "--slurm.mem-gb must be a finite"),
    (dict(exp_name="../escaped"), "--exp-name '../escaped': one folder name inside --run-dir"),
    (dict(exp_name="/tmp/elsewhere"), "one folder name"),
    (dict(exp_name=""), "one folder name"),
    (dict(exp_name="cache"), "one folder name"),
    (dict(demos=str(Path(__file__).parent)), "a folder: give one file in it"),
    (dict(job=runs.RunOptions(run_dir=__file__)), "a file, not a folder"),
    (dict(job=runs.RunOptions(run_dir=f"{__file__}/runs")), "is not a folder that can be written to"),
])
def test_bad_settings_are_refused_before_anything_is_built(bad, message):
    with pytest.raises(ValueError, match=message):
        reacher.Args(**bad)


@pytest.mark.skipif(reacher.torch.cuda.is_available(), reason="a GPU is here")
def test_device_cuda_without_a_gpu_is_refused_at_once():
    with pytest.raises(ValueError, match="no CUDA device"):
        reacher.Args(job=runs.RunOptions(device="cuda"))


def test_repeated_curves_and_seeds_count_once():
    args = reacher.Args(rewards=("dense", "dense", "sparse"), seeds=(3, 1, 3))
    assert args.rewards == ("dense", "sparse") and args.seeds == (3, 1)


@pytest.mark.slow
def test_a_replay_memory_larger_than_memory_gives_one_line(repo_root, tmp_path):
    out = run_cli("--rewards", "dense", "--total-timesteps", str(10 ** 12), "--buffer-size", str(10 ** 12),
                  "--n-demos", "2", "--episode-len", "10", "--workers", "1", "--run-dir", str(tmp_path),
                  cwd=repo_root)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("error: out of memory")


def test_cli_bad_demo_file_gives_one_line(command, tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.zeros((2, 5, 3)))
    code, err = command(reacher, "--demos", bad, "--rewards", "proposed", "--run-dir", tmp_path)
    assert code == 1 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("error:") and "needs 7" in err


def test_demonstrations_that_never_move_are_refused_before_any_work(command, tmp_path):
    still = tmp_path / "z.npz"
    np.savez(still, states=np.zeros((20, 61, 7), "f4"))
    code, err = command(reacher, "--preset", "smoke", "--demos", still, "--rewards", "proposed", "--run-dir",
                        tmp_path / "runs")
    assert code == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "z.npz: 'states' never change within an episode" in err
    assert not list((tmp_path / "runs").glob("cache/*/*.pt"))  # no model was fitted


def test_a_demos_file_is_described_and_its_level_stands_beside_the_analytic_experts(tmp_path, capsys):
    args = replace(reacher.Args(), n_demos=10, episode_len=50, eval_episodes=2)
    states, actions, final = reacher.generate_demos(args)
    common.save_npz(tmp_path / "demos.npz", states=states, actions=actions)
    args = replace(args, demos=str(tmp_path / "demos.npz"))
    reacher.expert_data(args, tmp_path)
    said = capsys.readouterr().out
    assert f"10 episodes, final distance median {np.median(final):.4f}" in said and "analytic expert" in said
    levels = reacher.reference_levels(args)
    assert levels["the --demos episodes"] == pytest.approx(final.mean(), abs=1e-6) and "expert" in levels


def test_user_demo_file_with_actions_feeds_bc_and_bad_actions_are_refused(tmp_path):
    args = replace(reacher.Args(), n_demos=10, episode_len=50)
    states, actions, _ = reacher.generate_demos(args)
    common.save_npz(tmp_path / "demos.npz", states=states, actions=actions)
    paths = reacher.train_models(
        replace(args, demos=str(tmp_path / "demos.npz"), model_epochs=1), tmp_path, {"bc"}
    )
    assert paths[("bc", 1)]["model_file"].exists()
    common.save_npz(tmp_path / "nan.npz", states=states, actions=np.full_like(actions, np.nan))
    with pytest.raises(common.DemoError, match="NaN"):
        reacher.train_models(replace(args, demos=str(tmp_path / "nan.npz")), tmp_path, {"bc"})


@pytest.mark.slow
def test_contrast_reward_ranks_expert_above_random_and_pays_doing_nothing_about_zero(tmp_path):
    """theta (expert) against theta_0 (random actions), the paper's input: fresh expert transitions
    rank above random ones, and doing nothing earns no more than random actions."""
    args = replace(reacher.Args(), n_demos=60, model_epochs=5, model_input="history")
    models = reacher.calibrated(args, reacher.train_models(args, tmp_path, {"contrast"}))
    # the first 40 steps of fresh episodes, where the expert still moves (it then rests on the target,
    # which both models predict: the contrast pays that about nothing, as it pays doing nothing)
    rewards = reacher.analyse_rewards(replace(args, episode_len=40), models, tmp_path, episodes=20)
    expert, random_play, still = rewards["contrast, as trained: k(e) - k(e_0)"]
    print(
        f"contrast: expert {expert.mean():.3f}, random median {np.median(random_play):.3f}, still "
        f"{still.mean():.4f}"
    )
    assert common.auc(expert, random_play) > 0.75  # chance: 0.5; with the velocity-free input 0.07 (docs/reacher.md)
    # doing nothing earns no more than random play (the paper's reward pays it far more: docs/reacher.md)
    assert still.mean() <= np.median(random_play) + 0.01 * (expert.mean() - np.median(random_play))
    assert "| contrast, as trained" in (tmp_path / "reward_analysis.md").read_text()
    # the same reward as a picture: over a grid of actions, the expert's scores in the upper half
    maps = reacher.reward_maps(args, models, tmp_path)
    ranks = [np.mean(r <= e) for r, _, e in zip(*maps["contrast, as trained: k(e) - k(e_0)"])]
    print("contrast: the expert's action pays at least as much as", ranks, "of the grid")
    assert np.median(ranks) >= 0.5 and (tmp_path / "reward_maps.png").stat().st_size > 10_000


def test_the_smoke_preset_runs_the_papers_curve_beside_the_hand_crafted_one(smoke_run):
    """The quick suite's run of the script, end to end (every curve: the slow suite's test below)."""
    exp, curves = smoke_run(reacher, ("dense", "proposed"))
    for name, metrics in curves.items():
        assert len(metrics["step"]) == 2 and np.isfinite(metrics["score"]).all()
    assert "| proposed (8), as trained" in (exp / "reward_analysis.md").read_text()
    assert "| proposed (8) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000


@pytest.mark.slow
def test_the_smoke_preset_runs_every_curve_end_to_end(smoke_run, command):
    """Every curve, two workers, GIFs, and a finished run reused; the pool of runs started as on Windows (no
    fcntl, no fork server, no CPU affinity call: conftest.as_on_windows), which must end as on Linux."""
    exp, curves = smoke_run(reacher, workers=2, gif=True, windows=True)
    for name, metrics in curves.items():
        assert len(metrics["step"]) == (1 if name == "bc" else 2) and np.isfinite(metrics["score"]).all()
    assert "| proposed (8), as trained" in (exp / "reward_analysis.md").read_text()
    assert "| proposed (8) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000
    frames, size = gif_frames(exp / "proposed" / "seed1" / "policy.gif")  # every other step of 60 (pillow
    assert 2 <= frames <= 30 and size == (200, 200)  # merges a frame equal to the one before it)
    header = (exp / "proposed" / "seed1" / "metrics.csv").read_text().splitlines()[0]
    assert header.split(",")[4:8] == ["reward_mean", "critic_loss", "actor_loss", "q_mean"]
    code, _ = command(reacher, "--preset", "smoke", "--rewards", "dense", "--run-dir", exp.parent)
    assert code == 0 and "reused" in command.out  # finished runs are reused, not retrained


def transitions(states):
    """(s_t, s_{t+1}) of every step of these episodes, as two arrays."""
    return np.concatenate([s[:-1] for s in states]), np.concatenate([s[1:] for s in states])


@pytest.mark.slow
def test_gaifo_discriminator_tells_expert_from_random_transitions_it_never_saw(tmp_path):
    """D, trained as a GAIfO run trains it against the agent's early (random) play, pays fresh expert
    transitions more than fresh random ones."""
    args = replace(reacher.Args(), episode_len=60)
    demos = tmp_path / "demos.npz"
    common.save_npz(demos, states=reacher.generate_demos(args, episodes=200)[0])
    common.seed_everything(0)
    gaifo = reacher.gaifo_for(args, runs.Run("gaifo", 1, str(tmp_path), demo_file=str(demos)), "cpu")
    agent = [torch.as_tensor(v) for v in transitions(reacher.random_play(args, 200, seed=1))]
    rng = np.random.default_rng(0)
    for _ in range(2000):
        idx = rng.integers(0, len(agent[0]), 64)
        gaifo.update((agent[0][idx], agent[1][idx]), rng)
    expert = transitions(reacher.generate_demos(args, seed=777, episodes=10)[0])
    random_play = transitions(reacher.random_play(args, 10, seed=888))
    pays = [gaifo.reward(*t).numpy() for t in (expert, random_play)]
    print(f"GAIfO: AUC expert > random {common.auc(*pays):.3f}")
    assert common.auc(*pays) > 0.95  # chance: 0.5; with the runs' weight (no penalty) 0.998, with DAC's 10 0.86
    env = reacher.ShapedReward(reacher.ReacherEnv(), "gaifo", args, gaifo)
    env.reset(seed=5)
    _, reward, *_ = env.step(np.zeros(2, np.float32))  # r_env of a = 0 is 0: the reward is D's logit
    assert np.isfinite(reward) and reward != 0


def test_bco_inverse_model_recovers_the_actions_of_fresh_random_transitions():
    args = replace(reacher.Args(), episode_len=60)
    play = reacher.random_play(args, 40, seed=1)
    obs, next_obs = transitions(play)
    actions = next_obs[:, 3:5] / reacher.SPEED  # theta_dot = 0.05 a: the actions, away from theta2's limits
    inverse = reacher.InverseModel(obs.mean(0), obs.std(0) + 1e-6)
    common.fit(inverse, np.concatenate([obs, next_obs], 1), actions, 10)
    fresh_obs, fresh_next = transitions(reacher.random_play(args, 10, seed=999))
    with torch.no_grad():
        got = inverse(torch.as_tensor(np.concatenate([fresh_obs, fresh_next], 1))).numpy()
    error = np.abs(got - fresh_next[:, 3:5] / reacher.SPEED).mean()
    print(f"BCO inverse model: mean absolute action error {error:.3f} (actions in [-1, 1])")
    assert error < 0.1  # a model that says 0: 0.5


def test_bco_clones_a_policy_that_beats_random_play(tmp_path):
    args = replace(reacher.Args(), episode_len=60, total_timesteps=1200, eval_every=600, eval_episodes=10)
    states, _, _ = reacher.generate_demos(args, episodes=100)
    common.save_npz(tmp_path / "demos.npz", states=states)
    reacher.train_curve(args, runs.Run("bco", 1, str(tmp_path / "bco"), demo_file=str(tmp_path / "demos.npz")))
    score = plots.read_metrics(tmp_path / "bco" / "metrics.csv")["score"]
    rng = np.random.default_rng(0)
    def random_policy(obs):
        return torch.as_tensor(rng.uniform(-1, 1, (len(obs), 2)))

    random_score = reacher.evaluate(random_policy, args, "cpu")[0]
    print(f"BCO: final distance {score[-1]:.3f}, uniformly random actions {random_score:.3f}")
    assert len(score) == 2 and score[-1] < 0.85 * random_score  # 0.154 against 0.216 here
