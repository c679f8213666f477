import importlib.util
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

import common
import mario

HAVE_GAME = sys.version_info >= (3, 13) and importlib.util.find_spec("gym_super_mario_bros") is not None
needs_game = pytest.mark.skipif(not HAVE_GAME, reason="gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")


@pytest.fixture(scope="module")
def env():
    if not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    env = mario.make_env(mario.Args())
    yield env
    env.close()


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
    six, one = mario.make_env(mario.Args(), stack=False), mario.make_env(replace(mario.Args(), action_repeat=1),
                                                                         stack=False)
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
def test_expert_search_goes_far_beyond_random_play():
    args = mario.Args()
    env = mario.make_env(args, stack=False)
    actions, flag, x = mario.search_play(env, mario.PLAYERS[0], np.random.default_rng(0), 3000)
    frames, info = mario.record(env, actions)
    assert info["x_pos"] == x and frames.shape[1:] == (120, 128, 3) and len(frames) == len(actions) + 1
    rng, random_x = np.random.default_rng(0), []
    for _ in range(3):
        env.reset()
        for _ in range(args.episode_len):
            _, _, terminated, truncated, info = env.step(int(rng.integers(14)))
            if terminated or truncated:
                break
        random_x.append(info["x_pos"])
    print(f"expert x {x} (flag {flag}); random play x {random_x}")
    assert x > 2000 and x > 4 * max(random_x)
    env.close()


@needs_game
def test_videos_of_another_size_are_usable_and_bad_ones_refused(tmp_path):
    args = mario.Args()
    env = mario.make_env(args, stack=False)
    frames, _ = mario.record(env, [mario.RIGHT_B] * 15)  # before the first Goomba
    env.close()
    common.save_npz(tmp_path / "video.npz", frames=frames.repeat(2, 1).repeat(2, 2))  # full 240 x 256 size
    got, _, _ = mario.expert_data(replace(args, demos=str(tmp_path / "video.npz")), tmp_path)
    assert len(got) == 1 and got[0].shape == (16, 42, 42)
    assert np.abs(got[0].astype(int) - np.stack([common.gray_resize(f, 42) for f in frames])).max() <= 2
    common.save_npz(tmp_path / "short.npz", frames=frames[:2])
    with pytest.raises(common.DemoError, match="too few frames"):
        mario.expert_data(replace(args, demos=str(tmp_path / "short.npz"), demo_skip=2), tmp_path)


def test_cli_rejects_bad_values(repo_root, tmp_path):
    for argv, message in ((["--rewards", "nope"], "unknown ['nope']"), (["--demo-skip", "0"], "at least 1")):
        out = subprocess.run([sys.executable, "mario.py", *argv, "--run-dir", str(tmp_path)], cwd=repo_root,
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_the_3d_cnn_predicts_a_frame_and_the_rewards_follow_the_paper():
    model = mario.InternalModel(filters=4)
    obs = np.random.default_rng(0).integers(0, 256, (3, 4, 42, 42), dtype=np.uint8)
    pred = model(mario.torch.as_tensor(obs)).detach()
    assert pred.shape == (3, 42, 42) and 0 <= float(pred.min()) and float(pred.max()) <= 1
    e = mario.prediction_error(model, obs, obs[:, -1])
    assert e.shape == (3,) and (e > 0).all() and (e <= 1).all()
    assert np.allclose(mario.proposed_reward(np.array([0.01, 0.03, 0.05]), 0.03), [0.02, 0.0, 0.0])
    assert np.allclose(mario.naive_reward(np.array([0.0, 0.2])), [1.0, 0.8])


@pytest.mark.skipif(sys.version_info >= (3, 13), reason="only an older Python lacks the game")
def test_on_an_older_python_mario_says_in_one_line_what_it_needs(repo_root, tmp_path):
    out = subprocess.run([sys.executable, "mario.py", "--run-dir", str(tmp_path)], cwd=repo_root, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "needs Python 3.13" in out.stderr
