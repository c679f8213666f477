import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import common
from conftest import HAVE_GAME, needs_game
import mario


@pytest.fixture(scope="module")
def env():
    if not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    env = mario.make_env(mario.Args())
    yield env
    env.close()


def test_the_workers_channels_last_reward_equals_the_models_own_to_float_rounding():
    """VideoReward runs the 3D-CNNs on channels-last weights (faster): the same rewards as the models as
    trained, for the proposed curve and the contrast."""
    torch = mario.torch
    torch.manual_seed(0)
    models = [mario.InternalModel(8).eval() for _ in range(2)]
    copies = [mario.InternalModel(8).eval() for _ in range(2)]
    for model, copy in zip(models, copies):
        copy.load_state_dict(model.state_dict())
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (6, 4, 42, 42), dtype=np.uint8)
    next_frames = rng.integers(0, 256, (6, 42, 42), dtype=np.uint8)
    e, e0 = (mario.prediction_error(m, obs, next_frames) for m in models)
    proposed = mario.VideoReward("proposed", copies[0], zeta=float(np.median(e)))
    contrast = mario.VideoReward("contrast", copies[0], reference=copies[1], sigma2=float(np.median(e) ** 2))
    assert copies[0].net[0].weight.is_contiguous(memory_format=torch.channels_last_3d)
    assert np.allclose(proposed(obs, next_frames), mario.hinge_reward(e, np.median(e)), atol=1e-6)
    expected = common.contrast_reward(e, e0, np.median(e) ** 2)
    assert np.allclose(contrast(obs, next_frames), expected, atol=1e-6)
    assert proposed(obs, next_frames).max() > 0  # the hinge is open for half of them
    proposed.bfloat16 = True  # --fast: within 0.1 % of e (e is about 0.3 here)
    assert np.allclose(proposed(obs, next_frames), mario.hinge_reward(e, np.median(e)), atol=3e-4)


@needs_game
def test_wrappers_shapes_dtypes_and_actions(env):
    obs, info = env.reset()
    assert env.action_space.n == 14 == len(mario.ACTIONS)
    assert obs.shape == (4, 42, 42) and obs.dtype == np.uint8 and (obs[0] == obs[3]).all()
    obs2, reward, terminated, truncated, info = env.step(mario.RIGHT_B)
    assert obs2.shape == (4, 42, 42) and (obs2[:3] == obs[1:]).all() and not terminated
    assert info["x_pos"] > 40 and info["world"] == 1 and info["stage"] == 1


@needs_game
def test_an_action_is_held_for_six_frames_and_frames_are_copies():
    six, one = mario.make_env(mario.Args(), stack=False), mario.make_env(
        replace(mario.Args(), action_repeat=1), stack=False
    )
    first, _ = six.reset()
    one.reset()
    kept = [six.step(mario.RIGHT_B)[0] for _ in range(10)]
    for _ in range(60):
        frame, _, _, _, info = one.step(mario.RIGHT_B)
    assert (kept[-1] == frame).all()  # 10 steps of 6 frames = 60 single frames
    assert len({k.tobytes() for k in kept}) == 10 and not np.shares_memory(kept[0], kept[1])
    six.close(), one.close()


@needs_game
def test_a_lost_life_ends_the_episode_and_reset_starts_at_the_stage_start(env):
    env.reset()
    for _ in range(400):  # running right into the first Goomba
        _, _, terminated, truncated, info = env.step(mario.RIGHT)
        if terminated:
            break
    assert terminated and not info["flag_get"] and (info["is_dying"] or info["is_dead"])
    _, info = env.reset()
    assert info["x_pos"] == 40 and info["world"] == 1 and info["stage"] == 1 and info["time"] == 400


@needs_game
def test_videos_of_another_size_are_usable_and_bad_ones_refused(tmp_path):
    args = mario.Args()
    env = mario.make_env(args, stack=False)
    frames, _ = mario.record(env, [mario.RIGHT_B] * 15)  # before the first Goomba
    env.close()
    common.save_npz(tmp_path / "video.npz", frames=frames.repeat(2, 1).repeat(2, 2))  # full 240 x 256 size
    got = mario.expert_data(replace(args, demos=str(tmp_path / "video.npz")), tmp_path)[0]
    assert len(got) == 1 and got[0].shape == (16, 42, 42)
    assert np.abs(got[0].astype(int) - np.stack([common.gray_resize(f, 42) for f in frames])).max() <= 2
    common.save_npz(tmp_path / "short.npz", frames=frames[:2])
    with pytest.raises(common.DemoError, match="too few frames"):
        mario.expert_data(replace(args, demos=str(tmp_path / "short.npz"), demo_skip=2), tmp_path)
    common.save_npz(tmp_path / "black.npz", frames=np.zeros_like(frames))
    with pytest.raises(common.DemoError, match="black.npz: the frames never change within an episode"):
        mario.expert_data(replace(args, demos=str(tmp_path / "black.npz")), tmp_path)
    common.save_npz(tmp_path / "one_black.npz", frames=np.stack([frames, np.zeros_like(frames)]))
    with pytest.raises(common.DemoError, match="video 1: its frames are all the same"):
        mario.expert_data(replace(args, demos=str(tmp_path / "one_black.npz")), tmp_path)


def test_curves_that_read_no_internal_model_train_none_and_analyse_nothing(tmp_path, monkeypatch):
    """Delta position, GAIfO and BCO read the game or the videos: no 3D-CNN for them (minutes on a CPU)."""
    videos = tmp_path / "videos.npz"
    monkeypatch.setattr(mario, "expert_data", lambda args, cache: ([], "key", [{"x": 3161}], videos))
    monkeypatch.setattr(mario, "train_internal_model", lambda *a: pytest.fail("theta' was trained"))
    monkeypatch.setattr(mario, "train_reference", lambda *a: pytest.fail("theta_0 was trained"))
    args = replace(mario.Args(), rewards=("position", "gaifo", "bco"))
    models, report = mario.prepare_reward(args, tmp_path / "cache", tmp_path)
    assert models == {"gaifo": {"demo_file": videos}, "bco": {"demo_file": videos}} and report == [{"x": 3161}]
    assert not list(tmp_path.iterdir())  # no reward_analysis.md
    with pytest.raises(pytest.fail.Exception, match="theta' was trained"):  # a curve that reads it does
        mario.prepare_reward(replace(args, rewards=("position", "proposed")), tmp_path / "cache", tmp_path)


def test_cli_rejects_bad_values(command, tmp_path):
    for argv, message in ((["--rewards", "nope"], "'nope'"), (["--demo-skip", "0"], "at least 1")):
        code, err = command(mario, *argv, "--run-dir", tmp_path)
        assert code == 2 and message in err and "Traceback" not in err


def test_the_3d_cnn_predicts_a_frame_and_the_rewards_follow_the_paper():
    model = mario.InternalModel(filters=4)
    obs = np.random.default_rng(0).integers(0, 256, (3, 4, 42, 42), dtype=np.uint8)
    pred = model(mario.torch.as_tensor(obs)).detach()
    assert pred.shape == (3, 42, 42) and 0 <= float(pred.min()) and float(pred.max()) <= 1
    e = mario.prediction_error(model, obs, obs[:, -1])
    assert e.shape == (3,) and (e > 0).all() and (e <= 1).all()
    assert np.allclose(mario.hinge_reward(np.array([0.01, 0.03, 0.05]), 0.03), [0.02, 0.0, 0.0])
    assert np.allclose(mario.linear_reward(np.array([0.0, 0.2]), 1.0), [1.0, 0.8])
    errors = np.array([0.0, 0.5, 100.0])
    assert np.allclose(mario.linear_reward(errors, 1.0), [1.0, 0.5, -99.0])
    assert np.allclose(mario.hinge_reward(errors, 0.7), [0.7, 0.2, 0.0])  # nothing below the threshold
    # hinge: r = max(0, zeta - e)
    assert np.allclose(mario.hinge_reward(np.array([0.01, 0.025, 0.5]), 0.025), [0.015, 0.0, 0.0])


@pytest.mark.skipif(sys.version_info >= (3, 13), reason="only an older Python lacks the game")
def test_on_an_older_python_mario_says_in_one_line_what_it_needs(repo_root, tmp_path):
    out = subprocess.run(
        [sys.executable, "mario.py", "--run-dir", str(tmp_path)],
        cwd=repo_root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "needs Python 3.13" in out.stderr
    assert not any(tmp_path.iterdir())  # nothing written


# ---------------------------------------------------------------------------
# Part 2: A3C, ICM, the four rewards, the run's processes
# ---------------------------------------------------------------------------
def _adam_steps(model, state, n, seed):
    optimizer = mario.shared_adam(model, state, 1e-2)
    mario.torch.manual_seed(seed)
    for _ in range(n):
        for p in model.parameters():
            p.grad = mario.torch.randn_like(p)
        optimizer.step()


@pytest.mark.slow
def test_the_shared_adam_state_is_shared_between_worker_processes():
    model = mario.nn.Linear(3, 2)
    model.share_memory()
    state = mario.shared_adam_state(model)
    before = [p.detach().clone() for p in model.parameters()]
    ctx = mario.torch.multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_adam_steps, args=(model, state, 5, seed)) for seed in (1, 2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert all(float(s["step"]) == 10 for s in state)  # both workers' 5 steps advanced one counter
    assert all(float(s["exp_avg_sq"].abs().sum()) > 0 for s in state)
    # the shared weights moved
    assert all(not mario.torch.equal(b, p) for b, p in zip(before, model.parameters()))


def test_icm_losses_go_down_on_a_fixed_batch():
    mario.torch.manual_seed(0)
    icm = mario.ICM()
    rng = np.random.default_rng(0)
    obs = mario.torch.as_tensor(rng.integers(0, 256, (16, 4, 42, 42), dtype=np.uint8))
    nxt = mario.torch.as_tensor(np.roll(obs.numpy(), 3, axis=-1))  # the next view: the scene shifted
    actions = mario.torch.as_tensor(rng.integers(0, 14, 16))
    optimizer = mario.torch.optim.Adam(icm.parameters(), 1e-3)
    first = None
    for _ in range(60):
        inverse, forward = icm.losses(obs, nxt, actions)
        first = first or (float(inverse.detach()), float(forward.mean().detach()))
        optimizer.zero_grad()
        (0.8 * inverse + 0.2 * forward.mean()).backward()
        optimizer.step()
    assert float(inverse.detach()) < 0.5 * first[0] and float(forward.mean().detach()) < 0.5 * first[1]


@needs_game
def test_each_reward_on_a_scripted_transition(env):
    args = mario.Args()
    obs0, info0 = env.reset()
    for _ in range(10):  # get going
        obs1, _, _, _, info1 = env.step(mario.RIGHT_B)
    obs2, _, _, _, moved = env.step(mario.RIGHT_B)  # moving right
    env.reset()
    still = env.step(mario.NOOP)[4]  # standing still at the start
    assert (
        mario.game_reward("position", moved, info1) == 1.0
        and mario.game_reward("position", still, info0) == 0.0
    )
    assert mario.game_reward("score", moved, info1) == 0.0 == mario.game_reward("score", still, info0)
    agent = mario.ActorCritic(curiosity=True)
    rollout = {"obs": [obs1, obs2], "infos": [info1, moved], "actions": [mario.RIGHT_B]}
    assert mario.rollout_rewards(args, "position", agent, rollout)[0].tolist() == [1.0]
    curiosity = mario.rollout_rewards(args, "curiosity", agent, rollout)[0].sum()
    _, forward = agent.icm.losses(*(mario.torch.as_tensor(o[None]) for o in (obs1, obs2)),
                                  mario.torch.as_tensor([mario.RIGHT_B]))
    assert curiosity == pytest.approx(args.icm_eta * float(forward[0].detach()), rel=1e-5) and curiosity > 0
    theta = mario.InternalModel(filters=4)
    e = float(mario.prediction_error(theta, obs1[None], obs2[-1][None])[0])
    for zeta, want in ((e + 0.01, 0.01), (e - 0.01, 0.0)):  # the hinge: only an error below zeta pays
        proposed, _ = mario.rollout_rewards(
            args, "proposed", agent, rollout, mario.VideoReward("proposed", theta, zeta=zeta)
        )
        assert proposed.sum() == pytest.approx(want, abs=1e-6)


@pytest.fixture(scope="module")
def small_analysis(tmp_path_factory):
    """A small internal model (4 filters, 3 epochs) on 3 short search videos, and its reward analysis (2
    episodes of random play, 400 steps at most)."""
    if not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    args = replace(mario.Args(), n_videos=3, search_budget=400, model_filters=4, model_epochs=3,
                   random_episodes=2, episode_len=400)
    cache = tmp_path_factory.mktemp("cache")
    demos, key, report, videos = mario.expert_data(args, cache)
    model = mario.load_model(mario.train_internal_model(args, cache, demos, key))
    reference = mario.load_model(mario.train_reference(args, cache, demos))
    analysis = mario.analyse_rewards(args, model, demos, reference, picture=cache / "reward_series.png")
    return dict(analysis, picture=cache / "reward_series.png", demos=demos, report=report,
                videos=Path(videos), args=args)


def another_look(video, palette=False, crop=False):
    """One of this emulator's videos as another recording might have it: the colours turned round (blue for
    red), or the score bar and 8 columns each side cut off, scaled back to the size given."""
    if crop:
        h, w = video.shape[1:3]
        kept = video[:, 16:, 8:w - 8]
        video = kept[:, (np.arange(h) * kept.shape[1] // h)][:, :, (np.arange(w) * kept.shape[2] // w)]
    return video[..., ::-1] if palette else video


@pytest.mark.slow
def test_videos_of_another_look_are_flagged_before_any_rl(small_analysis, tmp_path, monkeypatch):
    """--demos videos: theta learns from the first, and renderer_gap compares its error on the held-out
    second with that on this emulator's expert video (the third, never trained on). This emulator's own
    frames: not flagged; the same play in other colours or another crop: flagged (benchmarks/README.md
    quotes what this prints)."""
    played = {}
    play = mario.play

    def play_once(env, policy, episodes=1, steps=None, seed=0):
        """The three looks' standing still and random play are the same game: played once."""
        key = (policy.__code__, episodes, steps, seed)
        if key not in played:
            played[key] = play(env, policy, episodes, steps, seed)
        return played[key]

    monkeypatch.setattr(mario, "play", play_once)
    videos = common.load_videos(small_analysis["videos"])[:2]
    cache = small_analysis["videos"].parent
    this_game = mario.this_games_expert(small_analysis["args"], cache)
    ratios = {}
    for name, look in (("this emulator's", {}), ("colours turned round", dict(palette=True)),
                       ("score bar and sides cut off", dict(crop=True))):
        path = tmp_path / f"{len(ratios)}.npz"
        common.save_npz(path, frames=common.pad_episodes([another_look(v, **look) for v in videos]),
                        lengths=np.array([len(v) for v in videos]))
        args = replace(small_analysis["args"], demos=str(path), random_episodes=1, model_epochs=1)
        demos, key, _, _ = mario.expert_data(args, cache)
        model = mario.load_model(mario.train_internal_model(args, cache, demos, key))
        gap = mario.analyse_rewards(args, model, demos, this_game=this_game)["renderer_gap"]
        ratios[name] = gap["ratio"]
        errors = [row["error"] for row in gap["rows"].values()]
        print(f"{name}: median frame against this emulator's {gap['look']:.4f}; theta's error, median: "
              f"held-out video {errors[0]:.4f}, this emulator's expert {errors[1]:.4f}, random play "
              f"{errors[2]:.4f}, standing still {errors[3]:.4f}; ratio {gap['ratio']:.2f}; flagged "
              f"{gap['flagged']}")
        assert gap["flagged"] == (name != "this emulator's"), ratios


@pytest.mark.slow
def test_expert_search_goes_far_beyond_random_play(small_analysis):
    """The small analysis's three search videos (400 steps of search each) against its random play."""
    reached = [r["x"] for r in small_analysis["report"]]
    videos = common.load_videos(small_analysis["videos"])
    assert [len(v) for v in videos] == [r["frames"] for r in small_analysis["report"]]
    assert all(v.shape[1:] == (120, 128, 3) for v in videos)
    random_x = small_analysis["random_play_x_max"]
    print(f"expert x {reached}; random play x at most {random_x}")
    assert max(reached) > 2000 and min(reached) > 2.5 * random_x


@pytest.mark.slow
def test_standing_still_at_the_start_earns_about_nothing_after_calibration(small_analysis):
    zeta = small_analysis["zeta"]
    assert 0 < zeta < 0.2
    # zeta comes from the first 100 steps; 300 steps of standing still earn under 1 % of 300 * zeta
    assert 0 <= small_analysis["proposed"]["standing_still_300_steps"] < 0.01 * 300 * zeta
    # what the threshold is for (paper)
    assert small_analysis["naive"]["standing_still_300_steps"] > 0.9 * 300


@pytest.mark.xfail(
    strict=True,
    reason="measured, not reproduced: the model predicts a still screen better than expert "
    "play, so the hinge calibrated on standing still pays expert play almost nothing (docs/mario.md)",
)
@pytest.mark.slow
def test_the_reward_ranks_held_out_expert_play_above_random_play(small_analysis):
    assert small_analysis["proposed"]["margin"] > 0 and small_analysis["proposed"]["auc"] > 0.5


@pytest.mark.slow
def test_contrast_reward_pays_expert_play_more_than_random_play_and_standing_still(small_analysis):
    """theta' (expert videos) against theta_0 (random play from the start): what the hinge cannot do."""
    contrast = small_analysis["contrast"]
    print(
        {k: contrast[k] for k in ("expert_mean", "random_mean", "auc_ties_half", "standing_still_300_steps")}
    )
    # a small, weak pair (the full-size one: docs/mario.md): still ranked the right way round, where the
    # hinge's strict AUC is about 0 and the naive reward pays standing still about 1 a step
    assert contrast["auc_ties_half"] > 0.6 and contrast["expert_mean"] > contrast["random_mean"]
    assert abs(contrast["standing_still_300_steps"]) / 300 < 0.05  # the reward lies in [-1, 1]
    assert small_analysis["picture"].stat().st_size > 10_000  # these rewards, step by step


@needs_game
def test_the_smoke_preset_runs_the_papers_curve_beside_the_hand_crafted_one(smoke_run):
    """The quick suite's run of the script, end to end (every curve, on two workers: test_mario_runs.py)."""
    exp, curves = smoke_run(mario, ("position", "proposed"))
    for metrics in curves.values():
        assert list(metrics["step"]) == [0, 20] and (metrics["score"] >= 40).all()  # Mario starts at x = 40
    assert "| proposed (17) max(0, -e + zeta)" in (exp / "reward_analysis.md").read_text()
    assert (exp / "reward_series.png").stat().st_size > 10_000 and (exp / "figure.png").stat().st_size > 10_000


# ---------------------------------------------------------------------------
# Part 3: the state-only peers, GAIfO's discriminator and BCO's inverse model
# ---------------------------------------------------------------------------
def random_transitions(env, n, seed):
    """n transitions of uniformly random play as D and M read them, and their actions."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()
    x, actions = [], []
    while len(x) < n:
        action = int(rng.integers(len(mario.ACTIONS)))
        next_obs, _, terminated, truncated, _ = env.step(action)
        x.append(mario.transition(np.stack([obs, next_obs]))[0])
        actions.append(action)
        obs = env.reset()[0] if terminated or truncated else next_obs
    return mario.torch.stack(x), mario.torch.as_tensor(actions)


@needs_game
def test_one_agent_step_from_a_standstill_moves_mario_by_under_a_pixel_at_42_x_42(env):
    """Why BCO's inverse model cannot name Mario's actions from one transition (docs/state_only.md)."""
    moved = {}
    for action in (mario.RIGHT, mario.RIGHT_B, mario.LEFT):
        env.reset()
        for _ in range(5):
            info = env.step(mario.NOOP)[4]
        moved[" + ".join(mario.ACTIONS[action])] = env.step(action)[4]["x_pos"] - info["x_pos"]
    print(f"x_pos moved by {moved} of the NES's 256 pixels")  # right 1, right + B 1, left -2 here
    assert all(0 < abs(dx) * mario.OBS_SIZE / 256 < 1 for dx in moved.values())


@pytest.fixture(scope="module")
def random_play(env):
    """500 random transitions to train D or M on, and 200 fresh ones to test them on."""
    return random_transitions(env, 500, seed=1), random_transitions(env, 200, seed=2)


@pytest.mark.slow
def test_gaifo_discriminator_tells_expert_from_random_transitions_it_never_saw(small_analysis, random_play):
    """D, trained as a GAIfO run trains it against the agent's early (random) play, pays the held-out expert
    video's transitions more than fresh random play. No frame of the game is all zero (GAIfO's absorbing
    state is the all-zero one: common.AbsorbingState)."""
    demos = small_analysis["demos"]
    (agent, _), (fresh, _) = random_play
    assert (agent.amax((2, 3)) > 0).all()  # no frame is all zero: the absorbing state is none of them
    common.seed_everything(0)
    train = mario.torch.cat([mario.transition(mario.stack(d)) for d in demos[:-1]])
    gaifo = common.GAIfO(mario.Discriminator(), (train,), mario.Args().gaifo_gp)
    rng = np.random.default_rng(0)
    for _ in range(150):
        gaifo.update((agent[rng.integers(0, len(agent), 32)],), rng)
    expert = gaifo.reward(mario.transition(mario.stack(demos[-1]))).numpy()  # the held-out video
    fresh = gaifo.reward(fresh).numpy()
    auc = common.auc(expert, fresh)
    print(f"GAIfO's D: AUC {auc:.3f}, mean reward expert {expert.mean():.2f}, random {fresh.mean():.2f}")
    assert auc > 0.9 and expert.mean() > fresh.mean()  # 1.000 here (+31 against -12 a step)


@pytest.mark.xfail(
    strict=True,
    reason="measured, not reproduced: at 42 x 42 one agent step moves Mario by under a pixel and his motion "
    "comes from the actions before, so M fitted on random play names fresh random actions at chance "
    "(docs/state_only.md)",
)
@pytest.mark.slow
def test_bco_inverse_model_recovers_marios_actions_on_fresh_random_transitions(random_play):
    (x, actions), (fresh, truth) = random_play
    common.seed_everything(0)
    inverse = mario.InverseModel()
    common.fit(inverse, x, actions, 10, batch_size=64, loss_fn=mario.F.cross_entropy)
    with mario.torch.no_grad():
        accuracy = float((inverse(fresh).argmax(1) == truth).float().mean())
    print(f"BCO's inverse model: accuracy {accuracy:.3f} on fresh random transitions (chance: 1/14)")
    assert accuracy > 2 / len(mario.ACTIONS)
