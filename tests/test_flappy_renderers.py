"""Videos drawn by another renderer (docs/flappy.md, "Your own videos"): --demos videos are redrawn as this game
draws (flappy.redraw), and renderer_gap, run before any RL, says what the reward learnt from them pays in the
game the agent trains in. A renderer of our own that draws the same play otherwise (another frame size, bird
sprite and anchor, play area, a bright background, other colours) is paid as this game's own videos are;
upside-down frames are flagged."""

from dataclasses import replace

import numpy as np
import pytest

import common
import flappy

pytestmark = pytest.mark.slow

H, W = 480, 320  # the other renderer's frame: taller and narrower than the game's 512 x 288 (its videos: 256 x 144)
GROUND = 0.86  # its ground line, as a fraction of the height (the game's: 0.79): a taller play area
SKY = (235, 235, 225)  # a bright sky, as the original game's day theme: in gray, brighter than the bird
PIPE = (110, 185, 50)
EARTH = (190, 150, 115)
BIRD = (250, 165, 30)  # orange-yellow, 40 x 30 px, drawn 6 px (of the game's) above where the game draws it


def other_renderer(env):
    """The game's state (the bird's height, the pipes) as another Flappy Bird draws it."""
    frame = np.empty((H, W, 3), np.uint8)
    frame[:] = SKY
    scale_y = GROUND * H / flappy.GROUND_Y  # its pixels per game pixel, vertically
    scale_x = W / flappy.WIDTH
    frame[int(GROUND * H):] = EARTH
    for x, gap_top in env.pipes:
        x0, x1 = max(int(x * scale_x), 0), min(int((x + flappy.PIPE_W) * scale_x), W)
        if x1 > x0:
            frame[:int(gap_top * scale_y), x0:x1] = PIPE
            frame[int((gap_top + flappy.GAP) * scale_y):int(GROUND * H), x0:x1] = PIPE
    top = int((env.y - 6) * scale_y)
    left = int(flappy.BIRD_X * scale_x)
    frame[max(top, 0):max(top + 30, 0), left:left + 40] = BIRD
    return frame


def expert_videos(n, steps, seed, draw):
    """n videos of this game's look-ahead expert, each frame drawn by `draw` (None: the game's own video frame)."""
    env = flappy.FlappyBirdEnv()
    expert = flappy.LookAheadExpert()
    videos = []
    for k in range(n):
        env.reset(seed=seed + k)
        frames = [draw(env) if draw else flappy.video_frame(env.render())]
        for _ in range(steps):
            crashed = env.step(expert(env))[2]
            frames.append(draw(env) if draw else flappy.video_frame(env.render()))
            if crashed:
                break
        videos.append(np.stack(frames))
    return videos


def gap_of(videos, tmp_path):
    tmp_path.mkdir()
    path = tmp_path / "their_videos.npz"  # as another program may write it: not compressed (quicker here)
    np.savez(path, frames=common.pad_episodes(videos), lengths=np.array([len(v) for v in videos]))
    args = replace(flappy.Args(), demos=str(path), episode_len=300, model_epochs=3)
    cache = tmp_path / "cache"
    demos, key = flappy.expert_data(args, cache)
    run_inputs = flappy.train_models(args, cache, demos, key, {"proposed"})
    flagged = flappy.renderer_gap(args, demos, run_inputs, tmp_path)
    return flagged, (tmp_path / "renderer_gap.md").read_text()


def share_and_auc(report):
    """(this game's expert's share of the video's reward, its AUC against random flapping) of the report."""
    row = next(line for line in report.splitlines() if line.startswith("| proposed (13), as trained |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    return float(cells[-2]), float(cells[-3])


def test_another_renderers_videos_redrawn_pay_this_games_expert_as_the_own_videos_do(tmp_path):
    """The game's own videos, given as --demos: not flagged. Another renderer's videos of the same play (a
    bright sky, as the original game's day theme; another frame, play area, bird sprite and anchor), redrawn
    as this game draws (flappy.redraw): the reward learnt from them ranks this game's expert above its random
    flapping as the own videos' does, pays it about as much, and is not flagged. The same videos upside down
    (frames read bottom-up, as OpenGL's glReadPixels returns them): flagged (docs/flappy.md, "Your own
    videos")."""
    own_videos = expert_videos(4, 300, 7000, None)
    same = np.mean([(flappy.redraw(v) == v).all((1, 2, 3)).mean() for v in own_videos])
    print(f"this game's own frames redrawn: {same:.1%} byte for byte")
    assert same >= 0.98  # measured: 99.8 % (the rest: a pipe beside the bird, cleared with its margin)
    flagged, own = gap_of(own_videos, tmp_path / "own")
    print(own)
    assert flagged == {"proposed (13), as trained": False} and "WARNING" not in own
    own_share, own_auc = share_and_auc(own)
    assert own_share >= 0.5 and own_auc >= 0.8  # measured: 0.835 and 0.932
    other_videos = expert_videos(4, 300, 7000, other_renderer)
    flagged, other = gap_of(other_videos, tmp_path / "other")
    print(other)
    assert flagged == {"proposed (13), as trained": False} and "WARNING" not in other
    _, other_auc = share_and_auc(other)
    assert other_auc >= 0.8  # measured: 0.940
    assert expert_reward(other) >= 0.8 * expert_reward(own)  # measured: 0.5235 against 0.4752
    flagged, upside_down = gap_of([v[:, ::-1] for v in other_videos], tmp_path / "upside_down")
    print(upside_down)
    assert flagged == {"proposed (13), as trained": True} and "WARNING" in upside_down  # share 0.028


def expert_reward(report):
    """The mean reward that the report's proposed reward pays this game's expert."""
    row = next(line for line in report.splitlines() if line.startswith("| proposed (13), as trained |"))
    return float(row.strip("|").split("|")[2])


def test_a_video_with_no_pipes_is_refused_with_its_reason(tmp_path):
    """redraw finds the play area by the pipes: a video of the bird alone is refused, in one line."""
    video = expert_videos(1, 60, 7000, other_renderer)[0]
    video[(video == PIPE).all(-1)] = SKY  # the pipes painted over
    with pytest.raises(common.DemoError, match="their_videos.npz: no pipes found moving"):
        flappy.redraw(video, "their_videos.npz")


if __name__ == "__main__":  # the full-size measurement of docs/flappy.md, "Your own videos"
    import argparse

    parser = argparse.ArgumentParser(description="Write 10 expert videos of 1000 steps drawn by the other "
                                                 "renderer (or, with --own, by this game) as a --demos file.")
    parser.add_argument("out")
    parser.add_argument("--own", action="store_true", help="this game's own video frames")
    options = parser.parse_args()
    videos = expert_videos(10, 1000, 7000, None if options.own else other_renderer)
    common.save_npz(options.out, frames=common.pad_episodes(videos),
                    lengths=np.array([len(v) for v in videos]))
    print(f"wrote {options.out}: {len(videos)} videos of {[len(v) for v in videos]} frames")
