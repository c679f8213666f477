import copy
import subprocess
import sys
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common
import torch
import runs
from conftest import gif_frames
import flappy


def test_env_passes_check_env():
    env = gym.make("InternalModelFlappyBird-v0").unwrapped
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (4, 80, 80) and obs.dtype == np.uint8 and (obs[0] == obs[3]).all()
    assert env.render().shape == (flappy.HEIGHT, flappy.WIDTH, 3)
    assert set(info) >= {"bird_y", "pipes_passed", "pipes"}


def test_a_flap_sets_the_speed_then_gravity_pulls():
    env = flappy.FlappyBirdEnv()
    env.reset(seed=0)
    ys = [env.y]
    for action in [1] + [0] * 14:
        env.step(action)
        ys.append(env.y)
    # speed -9 on the flap, +1 a step after it, never more than 10
    assert np.diff(ys).tolist() == [-9, -8, -7, -6, -5, -4, -3, -2, -1, 0, 1, 2, 3, 4, 5]
    for _ in range(15):
        env.step(0)
    assert env.vel == flappy.MAX_FALL


def test_pipes_move_four_pixels_and_come_at_a_fixed_spacing():
    env = flappy.FlappyBirdEnv()
    env.reset(seed=1)
    x0 = env.pipes[0][0]
    env.y = 200.0
    env.step(0)
    assert env.pipes[0][0] == x0 - flappy.PIPE_SPEED
    spawned = []
    for _ in range(300):  # keep the bird in the air, away from the pipes' test
        env.y, env.vel = 150.0, 0
        n = len(env.pipes)
        env.pipes = [[x, 150] for x, _ in env.pipes]  # gaps at the bird's height
        env.step(0)
        if len(env.pipes) > n:
            spawned.append(env.pipes[-1][0] - env.pipes[-2][0])
    assert len(spawned) >= 6 and all(140 <= d <= 160 for d in spawned)
    assert {env._new_pipe(0)[1] for _ in range(300)} == set(flappy.GAP_TOPS)  # gaps drawn at random


def test_collisions_end_the_episode_with_minus_one():
    env = flappy.FlappyBirdEnv()
    env.reset(seed=2)
    for t in range(200):  # never flapping: the ground
        _, reward, terminated, *_ = env.step(0)
        if terminated:
            break
    assert terminated and reward == -1.0 and env.y + flappy.BIRD_H >= flappy.GROUND_Y - 1
    env.reset(seed=2)
    env.pipes[0] = [
        flappy.BIRD_X + 10,
        250,
    ]  # the bird (y = 244) inside the upper pipe's column, above the gap
    _, reward, terminated, *_ = env.step(1)
    assert terminated and reward == -1.0
    env.reset(seed=2)
    env.pipes[0] = [flappy.BIRD_X + 10, 200]  # a gap 200..300 around the bird: no crash
    _, reward, terminated, *_ = env.step(0)
    assert not terminated and reward == 0.1


def test_passing_a_pipe_scores_one():
    env = flappy.FlappyBirdEnv()
    env.reset(seed=3)
    expert = flappy.LookAheadExpert()
    rewards = []
    for _ in range(120):
        _, r, terminated, _, info = env.step(expert(env))
        rewards.append(r)
    assert not terminated and rewards.count(1.0) == info["pipes_passed"] >= 2
    assert set(rewards) == {0.1, 1.0}


@pytest.mark.parametrize("scale", [1, 2, 3])
def test_bird_is_found_in_frames_within_a_pixel(scale):
    env, rng, errors = flappy.FlappyBirdEnv(), np.random.default_rng(0), []
    for seed in range(30):
        env.reset(seed=seed)
        for _ in range(int(rng.integers(0, 60))):
            if env.step(int(rng.random() < 0.15))[2]:
                break
        frame = env.render()
        if scale == 2:  # the generated videos' half size
            frame = frame.reshape(256, 2, 144, 2, 3).mean((1, 3)).round().astype(np.uint8)
        elif scale == 3:  # a larger video, 864 x 1536
            frame = frame.repeat(3, 0).repeat(3, 1)
        errors.append(
            abs(flappy.bird_position(frame) - (env.y + flappy.BIRD_H / 2) / flappy.HEIGHT) * flappy.HEIGHT
        )
    assert max(errors) <= 1.0, errors


def test_no_bird_is_nan():
    assert np.isnan(flappy.bird_position(np.zeros((512, 288, 3), np.uint8)))


@pytest.mark.slow
def test_expert_survives_1000_steps():
    for seed in (100, 101):
        env, expert = flappy.FlappyBirdEnv(), flappy.LookAheadExpert()
        env.reset(seed=seed)
        for _ in range(1000):
            _, _, terminated, _, info = env.step(expert(env))
            assert not terminated
        assert info["pipes_passed"] >= 25


@pytest.mark.parametrize("absorbing", [False, True])
def test_replay_rebuilds_the_env_observations_across_episodes_and_wraparound(absorbing):
    """Every stack the replay rebuilds is the env's own observation; in a GAIfO run (DAC's absorbing
    state) a crash leads to the all-zero stack, rebuilt as all zeros too, and no real frame is all zero."""
    env, rng = flappy.FlappyBirdEnv(), np.random.default_rng(0)
    env = common.AbsorbingState(env) if absorbing else env
    rb, seen = flappy.FrameReplay(150), {}
    obs, _ = env.reset(seed=0)
    rb.start(obs)
    for step in range(400):
        nxt, r, terminated, cut, _ = env.step(int(rng.random() < 0.1))
        truncated = step % 90 == 89 or cut
        i = (rb.pos - 1) % rb.size
        rb.add(1, r, nxt, terminated)
        seen[i] = (obs, nxt, terminated)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
            rb.start(obs)
    b_obs, _, _, b_next, b_done = rb.sample(500, np.random.default_rng(1), "cpu")
    oldest = (rb.pos - rb.count) % rb.size
    valid = [i for i in range(rb.size) if rb.has_next[i] and (i - oldest) % rb.size >= flappy.STACK]
    stacks = {i: (rb._stack(np.array([i]))[0], rb._stack(np.array([(i + 1) % rb.size]))[0]) for i in valid}
    for i, (o, n) in stacks.items():
        assert (o == seen[i][0]).all() and (n == seen[i][1]).all()
    absorbed = [i for i in valid if not seen[i][1].any()]
    if absorbing:  # crashes there are, and each led to s_a, bootstrapped (not done)
        assert rb.dones[valid].sum() == 0 and len(absorbed) >= 2
    else:
        assert rb.dones[valid].sum() >= 1 and not absorbed  # some terminations are in there
    assert all(seen[i][0][-1].any() for i in valid if seen[i][0].any())  # a real frame is never all zero
    sampled = {(bytes(o.numpy()), bytes(n.numpy())) for o, n in zip(b_obs, b_next)}
    assert sampled <= {(bytes(o), bytes(n)) for o, n in stacks.values()}


@pytest.mark.slow
def test_video_loader_accepts_other_sizes_and_refuses_bad_files(tmp_path):
    env, expert = flappy.FlappyBirdEnv(), flappy.LookAheadExpert()
    env.reset(seed=5)
    frames, heights = [env.render()], [env.y]
    for _ in range(30):
        env.step(expert(env))
        frames.append(env.render())
        heights.append(env.y)
    big = np.stack(frames).repeat(2, 1).repeat(2, 2)  # one RGB episode at 576 x 1024
    common.save_npz(tmp_path / "video.npz", frames=big)
    (video,) = common.load_videos(tmp_path / "video.npz")
    gray, found, _ = flappy.process_videos([video])
    assert gray[0].shape == (31, 80, 80)
    env.reset(seed=5)
    # the same 80x80 frame as the env's
    assert np.abs(gray[0][0].astype(int) - env.reset(seed=5)[0][-1]).max() <= 1
    assert np.abs(found[0] * flappy.HEIGHT - (np.array(heights) + flappy.BIRD_H / 2)).max() <= 1.0
    for name, arrays, message in (("float.npz", {"frames": big.astype(np.float32)}, "uint8"),
                                  ("key.npz", {"video": big}, "no array named 'frames'"),
                                  ("shape.npz", {"frames": big[0, :, :, 0]}, "shape"),
                                  ("small.npz", {"frames": big[:, :8, :8]}, "too small")):
        common.save_npz(tmp_path / name, **arrays)
        with pytest.raises(common.DemoError, match=message):
            common.load_videos(tmp_path / name)
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(common.DemoError, match="not an .npz file"):
        common.load_videos(tmp_path / "broken.npz")
    # a recorder's layout (round four): every episode's frames one after another, and their lengths
    common.save_npz(tmp_path / "recorded.npz", frames=big, lengths=np.array([12, 19]))
    first, second = common.load_videos(tmp_path / "recorded.npz")
    assert np.array_equal(first, big[:12]) and np.array_equal(second, big[12:])
    common.save_npz(tmp_path / "recorded.npz", frames=big, lengths=np.array([12, 20]))
    with pytest.raises(common.DemoError, match=r"need 'lengths' that sum to 31, got \(2,\) summing to 32"):
        common.load_videos(tmp_path / "recorded.npz")
    with pytest.raises(common.DemoError, match="no bird found"):
        flappy.process_videos([np.zeros((10, 512, 288, 3), np.uint8)])
    with pytest.raises(common.DemoError, match="0 .no flap. or 1"):
        flappy.process_videos([video], np.full((1, 30), 2))


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    """theta (and the contrast's theta_0) on 5 expert videos of 400 steps, 5 epochs each: with 10 the
    margins were wider (never flapping's contrast -0.012, at 5 epochs -0.033, the bound 0.05) and the fits
    took 24 s more."""
    cache = tmp_path_factory.mktemp("cache")
    args = replace(flappy.Args(), n_demos=5, episode_len=400, model_epochs=5)
    demos, key = flappy.expert_data(args, cache)
    path = flappy.train_models(args, cache, demos, key, {"proposed"})["proposed"]["model_file"]
    return args, demos, flappy.load_model(path), cache, path


@pytest.mark.slow
def test_proposed_reward_ranks_the_experts_move_above_the_other(small_model, tmp_path):
    """From the same states of fresh expert episodes: the reward of the expert's action
    against the reward of the other action (the counterfactual next frame)."""
    args, _, model, _, path = small_model
    reward = flappy.ShapedReward(flappy.FlappyBirdEnv(), "proposed", args, model).model_reward
    env, expert = flappy.FlappyBirdEnv(), flappy.LookAheadExpert()
    good, bad = [], []
    for seed in (50_000, 50_001):  # held out: the demos use seeds from 12345 on
        obs, _ = env.reset(seed=seed)
        for _ in range(300):
            action = expert(env)
            other = copy.deepcopy(env)
            other.step(1 - action)
            bad.append(reward(obs, other.render()))
            next_obs, *_ = env.step(action)
            good.append(reward(obs, env.render()))
            obs = next_obs
    good, bad = np.array(good), np.array(bad)
    print(f"reward of the expert's move {good.mean():.3f}, of the other move {bad.mean():.3f}, "
          f"expert's higher in {(good > bad).mean():.1%}")
    assert good.mean() > bad.mean() + 0.1  # rewards lie in [0, 1]
    assert (good > bad).mean() > 0.7
    # the same as a picture, along one fresh expert episode
    series = flappy.reward_series(args, {"proposed": dict(model_file=path)}, tmp_path)
    flap, no_flap, actions = series["proposed, next bird position (13), as trained"]
    chosen = np.where(actions == 1, flap, no_flap)
    assert len(actions) == 300 and (chosen >= np.where(actions == 1, no_flap, flap)).mean() > 0.7
    assert (tmp_path / "reward_series.png").stat().st_size > 10_000


@pytest.mark.slow
def test_contrast_reward_ranks_expert_above_random_flapping(small_model, tmp_path):
    """theta' (expert videos) against theta_0 (random flapping): on the held-out expert video and
    fresh videos, expert transitions rank above random ones and never flapping earns about nothing."""
    args, demos, _, cache, theta = small_model
    models = {"contrast": flappy.train_reference(args, cache, demos, theta)}  # theta_0 beside that theta
    rewards = flappy.analyse_rewards(args, demos, models, tmp_path)
    expert, random_play, never = rewards["contrast, as trained: k(e) - k(e_0)"]
    print(
        f"contrast: expert {expert.mean():.3f}, random median {np.median(random_play):.3f}, never "
        f"{never.mean():.4f}"
    )
    assert common.auc(expert, random_play) > 0.75  # chance: 0.5
    assert expert.mean() > 0.1 and abs(never.mean()) < 0.1 * expert.mean()  # never flapping: about nothing


def never_flap_video(seed, steps=5):
    """RGB frames of an episode in which the bird never flaps."""
    env = flappy.FlappyBirdEnv()
    env.reset(seed=seed)
    frames = [env.render()]
    for _ in range(steps):
        env.step(0)
        frames.append(env.render())
    return np.stack(frames)


def test_demo_file_without_actions_is_refused_for_bc(tmp_path):
    frames = never_flap_video(0)
    common.save_npz(tmp_path / "video.npz", frames=frames)
    args = flappy.Args(demos=str(tmp_path / "video.npz"), job=runs.RunOptions(run_dir=str(tmp_path)))
    with pytest.raises(common.DemoError, match="needs the expert's actions"):
        flappy.main(args)


def test_a_noise_video_and_an_object_actions_array_are_refused_in_one_line(tmp_path):
    noise = np.random.default_rng(0).integers(0, 256, (20, flappy.HEIGHT, flappy.WIDTH, 3), dtype=np.uint8)
    with pytest.raises(common.DemoError, match="spreads over more rows than one bird's in 100% of the frames"):
        flappy.process_videos([noise], source="noise.npz")
    still = np.zeros((20, flappy.HEIGHT, flappy.WIDTH, 3), np.uint8)
    still[:, 250:274, flappy.BIRD_X:flappy.BIRD_X + flappy.BIRD_W] = flappy.BIRD_RGB  # a yellow rectangle
    with pytest.raises(common.DemoError, match="the yellow found moves in 0% of the frames"):
        flappy.process_videos([still], source="still.npz")
    np.savez(tmp_path / "video.npz", frames=never_flap_video(0), actions=np.array([None] * 5, dtype=object))
    args = flappy.Args(demos=str(tmp_path / "video.npz"), job=runs.RunOptions(run_dir=str(tmp_path)))
    with pytest.raises(common.DemoError, match="holds Python objects"):
        flappy.expert_data(args, tmp_path)


def test_videos_at_another_frame_rate_are_refused_by_their_pipes_speed():
    """Round four: the game's own videos with every other frame kept pass the bird's checks (it moves at most
    twice as far a frame), but their pipes move 8 px a frame where the game moves them 4: one line."""
    frames, lengths, _, _ = flappy.generate_demos(replace(flappy.Args(), episode_len=120, n_demos=1))
    video = frames[0, :lengths[0]]
    assert flappy.pipe_speed(video) == flappy.PIPE_SPEED
    flappy.process_videos([video])
    with pytest.raises(common.DemoError, match="video 0: its pipes move 8 px a frame to the left, the game's 4"):
        flappy.process_videos([video[::2]])
    assert flappy.pipe_speed(video[:, :, ::-1]) == -flappy.PIPE_SPEED  # mirrored: named before the bird's checks
    with pytest.raises(common.DemoError, match="video 0: its pipes move 4 px a frame to the right.*mirrored"):
        flappy.process_videos([video[:, :, ::-1]])


def test_the_ground_line_of_a_renderer_with_scrolling_grass_stripes_is_where_the_pipes_end():
    """Round four: a real renderer's ground (flappy-bird-gymnasium's) has grass stripes that move in half
    the width, in short runs: they are not taken for pipes, and the ground line is where the pipes end."""
    T, h, w = 40, 128, 144
    pipe_w = flappy.PIPE_W * w // flappy.WIDTH
    moving = np.zeros((T, h, w), bool)
    for t in range(T):
        x = (100 - 2 * t) % w  # a pipe pair moving left, its gap at rows 40-70
        moving[t, :40, x:x + pipe_w] = moving[t, 70:100, x:x + pipe_w] = True
        stripes = (np.arange(w) + 2 * t) % 12 < 6  # the grass: 6 px of every 12, scrolling with the pipes
        moving[t, 100:110, stripes] = True
    assert flappy.ground_row(moving) == 100
    assert flappy.ground_row(np.zeros_like(moving)) is None


def test_the_background_of_a_video_is_numpys_nanmedian_over_its_frames_to_the_bit():
    """redraw's background: median_over_frames gives np.nanmedian's values, NaN (a pixel yellow in every
    frame sampled) left out, for odd and even counts, and NaN where a pixel has no number at all."""
    rng = np.random.default_rng(0)
    for frames in (1, 2, 7, 60):
        sample = rng.integers(0, 256, (frames, 30, 20, 3)).astype(np.float32)
        sample[rng.random(sample.shape) < 0.3] = np.nan
        sample[:, :2] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels
            expected = np.nanmedian(sample, axis=0)
        got = flappy.median_over_frames(sample)
        assert got.dtype == expected.dtype and np.array_equal(got, expected, equal_nan=True), frames
        assert np.isnan(got[:2]).all()


def run_cli(*argv, cwd):
    return subprocess.run(
        [sys.executable, "flappy.py", *argv], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def test_cli_rejects_bad_values(command, tmp_path):
    for argv, message in ((["--rewards", "game", "nope"], "'nope'"), (["--sigma", "0"], "--sigma"),
                          (["--train-frequency", "0"], "at least 1"),
                          (["--demos", "missing.npz"], "no such file")):
        code, err = command(flappy, *argv, "--run-dir", tmp_path)
        assert code == 2 and message in err and "Traceback" not in err


def test_a_gif_video_is_read_or_refused_with_what_it_needs(tmp_path):
    from PIL import Image  # pillow comes with matplotlib

    frames = never_flap_video(4)
    Image.fromarray(frames[0]).save(
        tmp_path / "v.gif", save_all=True, append_images=[Image.fromarray(f) for f in frames[1:]], duration=33
    )
    try:
        import imageio  # noqa: F401
    except ImportError:
        with pytest.raises(common.DemoError, match="needs imageio"):
            common.load_videos(tmp_path / "v.gif")
        return
    (video,) = common.load_videos(tmp_path / "v.gif")
    assert video.shape == (6, flappy.HEIGHT, flappy.WIDTH, 3) and video.dtype == np.uint8
    _, heights, _ = flappy.process_videos([video])  # GIF colours are quantised: the bird is still found
    assert np.isfinite(heights[0]).all()


def test_the_channels_last_q_network_of_fast_gives_the_same_q_values_and_gradients_to_float_rounding():
    """--fast lays the Q-network's weights out channels-last (faster convolutions): the same function."""
    torch = flappy.torch
    torch.manual_seed(0)
    default, *_ = flappy.q_networks(flappy.Args(), "cpu")
    torch.manual_seed(0)
    fast, *_ = flappy.q_networks(flappy.Args(job=runs.RunOptions(fast=True)), "cpu")
    assert fast.net[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert not default.net[0].weight.is_contiguous(memory_format=torch.channels_last)
    obs = torch.randint(0, 256, (8, flappy.STACK, 80, 80), dtype=torch.uint8)
    q, q_fast = default(obs), fast(obs)
    assert torch.allclose(q, q_fast, rtol=1e-5, atol=1e-6) and q.std() > 0
    q.square().sum().backward()
    q_fast.square().sum().backward()
    for p, p_fast in zip(default.parameters(), fast.parameters()):
        assert torch.allclose(p.grad, p_fast.grad, rtol=1e-4, atol=1e-6)


def test_the_q_networks_foreach_adam_steps_bit_for_bit_as_torchs_one_tensor_at_a_time_adam():
    """q_networks' Adam (foreach: faster) makes the figures' runs' updates exactly, bits included."""
    torch = flappy.torch
    torch.manual_seed(0)
    q, _, optimizer = flappy.q_networks(flappy.Args(), "cpu")
    reference = flappy.QNetwork()
    reference.load_state_dict(q.state_dict())
    one_at_a_time = torch.optim.Adam(reference.parameters(), lr=flappy.Args().learning_rate, foreach=False)
    obs = torch.randint(0, 256, (8, flappy.STACK, 80, 80), dtype=torch.uint8)
    before = q.net[0].weight.detach().clone()
    for _ in range(3):
        for net, opt in ((q, optimizer), (reference, one_at_a_time)):
            opt.zero_grad()
            net(obs).square().mean().backward()
            opt.step()
    assert all(torch.equal(a, b) for a, b in zip(q.parameters(), reference.parameters()))
    assert not torch.equal(q.net[0].weight, before)  # the steps moved the weights


@pytest.mark.slow
def test_a_run_stopped_later_resumes_from_its_second_checkpoint_to_the_same_metrics(
        tmp_path, assert_resumes_identically):
    """DQN, with a replay memory small enough to wrap around between checkpoints. Each checkpoint saves the
    replay slots written since the one before, and the slot whose transition was still to come when the one
    before was saved (it differed here before that)."""
    args = replace(flappy.Args(), total_timesteps=800, learning_starts=100, eval_every=200, eval_episodes=1,
                   episode_len=100, buffer_size=300, batch_size=8)
    assert_resumes_identically(flappy.train_run, args, "game", tmp_path, stop_at=3)


def test_the_smoke_preset_runs_the_papers_curve_beside_the_hand_crafted_one(smoke_run):
    """The quick suite's run of the script, end to end (every curve: the slow suite's test below)."""
    exp, curves = smoke_run(flappy, ("game", "proposed"))
    for name, metrics in curves.items():
        assert len(metrics["step"]) == 2 and (metrics["score"] >= 1).all()
    assert "| proposed (13)" in (exp / "reward_analysis.md").read_text()
    assert "| game reward (12) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000


@pytest.mark.slow
def test_the_smoke_preset_runs_every_curve_end_to_end(smoke_run):
    """Every curve, two workers and GIFs."""
    exp, curves = smoke_run(flappy, workers=2, gif=True)
    for name, metrics in curves.items():
        assert len(metrics["step"]) == (1 if name == "bc" else 2) and (metrics["score"] >= 1).all()
    for name in ("game", "proposed"):
        frames, size = gif_frames(exp / name / "seed1" / "policy.gif")  # every other frame of one episode,
        assert 1 <= frames <= 41 and size == (flappy.WIDTH // 2, flappy.HEIGHT // 2)  # half size
    assert "proposed, next bird position (13)" in (exp / "summary.md").read_text()
    assert "| proposed (13)" in (exp / "reward_analysis.md").read_text()
    assert "| game reward (12) | " in (exp / "summary.md").read_text() and (exp / "figure.png").stat().st_size > 10_000


def random_flapping(episodes, seed, steps=300):
    """Transitions of uniformly random flapping, as D and M read them, their actions, and whether the bird
    flew freely (below the top of the screen, where a flap does not show, and no crash)."""
    env = flappy.FlappyBirdEnv()
    rng = np.random.default_rng(seed)
    x, actions, free = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        for _ in range(steps):
            actions.append(int(rng.integers(2)))
            y = env.y
            next_obs, _, crashed, _, _ = env.step(actions[-1])
            x.append(flappy.transition(obs[None], next_obs[None])[0])
            free.append(y > -flappy.FLAP_SPEED and not crashed)
            obs = next_obs
            if crashed:
                break
    return torch.stack(x), torch.as_tensor(actions), np.array(free)


@pytest.mark.slow
def test_gaifo_discriminator_tells_expert_from_random_transitions_it_never_saw(small_model, tmp_path):
    """D, trained as a GAIfO run trains it against the agent's early (random) play, pays the held-out
    expert video's transitions more than fresh random flapping."""
    args, demos, *_ = small_model
    train = tmp_path / "demos.npz"
    common.save_npz(train, **flappy.video_file(demos["frames"][:-1], demos["heights"][:-1]))
    common.seed_everything(0)
    gaifo = flappy.gaifo_for(args, runs.Run("gaifo", 1, str(tmp_path), demo_file=str(train)), "cpu")
    agent, *_ = random_flapping(20, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(150):
        gaifo.update((agent[rng.integers(0, len(agent), 32)],), rng)
    expert = flappy.expert_transitions({name: v[-1:] for name, v in demos.items()})
    random_play, *_ = random_flapping(5, seed=888)
    auc = common.auc(gaifo.reward(expert).numpy(), gaifo.reward(random_play).numpy())
    print(f"GAIfO: AUC expert > random {auc:.3f}")
    assert auc > 0.75  # chance: 0.5


@pytest.fixture(scope="module")
def flap_model():
    """BCO's inverse model M fitted on 60 episodes of uniformly random flapping (about 3000 transitions)."""
    x, actions, _ = random_flapping(60, seed=1)
    common.seed_everything(0)
    inverse = flappy.InverseModel()
    common.fit(inverse, x, actions, 10, batch_size=64, lr=1e-3, loss_fn=flappy.F.cross_entropy)
    return inverse


@pytest.mark.slow
def test_bco_inverse_model_tells_a_flap_from_fresh_random_transitions(flap_model):
    fresh, truth, free = random_flapping(10, seed=999)
    with torch.no_grad():
        right = (flap_model(fresh).argmax(1) == truth).numpy()
    print(f"BCO inverse model: accuracy {right[free].mean():.3f} where the bird flies freely ({free.sum()} "
          f"transitions), {right[~free].mean():.3f} elsewhere ({(~free).sum()})")
    assert right[free].mean() > 0.75  # chance: 0.5; 0.84 here, from 3000 transitions (a BCO run keeps 20 000)


@pytest.mark.xfail(
    strict=True,
    reason="measured, not reproduced at this size: M, fitted on random flapping (half of it flaps), labels "
    "71 % of the expert's transitions as flaps (the expert flaps in 6 %), and the clone survives 19 steps "
    "against random flapping's 50 (docs/state_only.md)",
)
@pytest.mark.slow
def test_bco_clones_a_policy_that_beats_random_flapping(flap_model, small_model):
    """BCO's step at each evaluation (train_bco): M labels the expert's transitions, the policy is cloned."""
    args, demos, *_ = small_model
    expert = flappy.expert_transitions(demos)
    with torch.no_grad():
        labels = flap_model(expert).argmax(1)
    common.seed_everything(0)
    policy = flappy.QNetwork()
    common.fit(policy, expert[:, :flappy.STACK], labels, 5, batch_size=64, lr=args.learning_rate,
               loss_fn=flappy.F.cross_entropy)
    rng = np.random.default_rng(0)
    score, _ = flappy.evaluate(policy, args, "cpu", episodes=5)
    random_score, _ = flappy.evaluate(lambda obs: torch.as_tensor(rng.random((len(obs), 2))), args, "cpu", 5)
    print(f"BCO: labels {labels.float().mean():.2f} flaps; the clone survives {score:.0f} steps, uniformly "
          f"random flapping {random_score:.0f}")
    assert score > 2 * random_score
