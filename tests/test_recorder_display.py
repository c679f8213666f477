"""mover.py --record-demos on a real X display: Xvfb, matplotlib's Tk window, the pointer moved by xdotool."""

import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

import common
import mover

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    not (shutil.which("Xvfb") and shutil.which("xdotool")),
    reason="needs Debian's xvfb and xdotool (.ci/run installs them: apt-get install xvfb xdotool)",
)]
CANVAS = 500  # the recorder's figure: 5 x 5 inches at 100 dpi, the arena on the whole canvas


@pytest.fixture(scope="module")
def display():
    # -displayfd: Xvfb picks a free display number itself and writes it when it accepts clients (no race
    # with another X server); -noreset: by default an X server resets when its last client leaves, and a
    # client connecting during the reset is refused (measured: 17 of 300 quick connections), which is
    # what a window opening just after xdotool's check would meet
    read, write = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-noreset", "-screen", "0", "800x800x24",
                               "-nolisten", "tcp"], pass_fds=[write],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    with os.fdopen(read) as pipe:
        number = pipe.readline().strip()
    assert number.isdigit(), f"Xvfb did not start (exit {server.poll()})"
    env = dict(os.environ, DISPLAY=f":{number}", MPLBACKEND="TkAgg")
    assert subprocess.run(["xdotool", "getdisplaygeometry"], env=env, capture_output=True).returncode == 0
    yield env
    server.terminate()
    server.wait(timeout=10)


def xdotool(env, *argv):
    return subprocess.run(["xdotool", *argv], env=env, capture_output=True, text=True, timeout=30).stdout


def waypoints(seed):
    """The agent's start and a pointer path to the target of the recorder's episode `seed` that keeps
    clear of the obstacle: straight if the segment is clear, else by a point beside the obstacle."""
    env = mover.MoverEnv()
    env.reset(seed=seed)
    agent = np.array(env.body.position)
    target = env.target
    obstacle = env.obstacle
    direction = (target - agent) / np.linalg.norm(target - agent)
    closest = agent + np.clip((obstacle - agent) @ direction, 0, np.linalg.norm(target - agent)) * direction
    clearance = mover.OBSTACLE_R + mover.AGENT_R + 6
    if np.linalg.norm(closest - obstacle) > clearance:
        return agent, [target]
    side = closest - obstacle
    if np.linalg.norm(side) < 1e-6:
        side = np.array([-direction[1], direction[0]])
    detour = np.clip(obstacle + side / np.linalg.norm(side) * (clearance + 4), 5, mover.ARENA - 5)
    return agent, [detour, target]


def record_one_episode(env, path, seed):
    """Open the recorder, guide one episode to its target with the pointer, close the window; stdout."""
    proc = subprocess.Popen([sys.executable, "mover.py", "--record-demos", str(path)], env=env,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        window = []
        deadline = time.time() + 60
        while not window and time.time() < deadline:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            window = xdotool(env, "search", "--onlyvisible", "--name", "Figure").split()
            time.sleep(0.3)
        assert window, "the recorder's window did not open"
        window = window[0]
        time.sleep(1.0)  # its first draw
        saved = len(common.load_demos(path, dim=12)) if path.exists() else 0
        position, path_points = waypoints(seed)
        for point in path_points:
            x = int(point[0] / mover.ARENA * CANVAS)
            y = int((1 - point[1] / mover.ARENA) * CANVAS)
            xdotool(env, "mousemove", "--window", window, str(x), str(y))
            time.sleep(np.linalg.norm(point - position) / (mover.MAX_SPEED * 0.8) + 1.0)  # the agent follows
            position = point
        deadline = time.time() + 30
        while not (path.exists() and len(common.load_demos(path, dim=12)) > saved) and time.time() < deadline:
            time.sleep(0.2)
        xdotool(env, "key", "--window", window, "q")  # matplotlib's key that closes a figure
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    return out


def test_the_recorder_follows_the_pointer_on_a_real_display_and_a_second_session_appends(display, tmp_path):
    path = tmp_path / "recorded.npz"
    out = record_one_episode(display, path, seed=0)
    assert "episode 1: success" in out and f"saved 1 to {path}" in out
    first = common.load_demos(path, dim=12)
    assert len(first) == 1 and len(first[0]) > 10
    # the states follow the pointer: the agent passed each waypoint, and touched the target (its centre
    # then within TARGET_R + AGENT_R of the target's)
    for point in waypoints(0)[1]:
        assert np.min(np.linalg.norm(first[0][:, :2] * mover.ARENA - point, axis=1)) < 6.0
    assert np.linalg.norm(first[0][-1, 8:10]) * mover.ARENA < mover.TARGET_R + mover.AGENT_R + 2.5
    out = record_one_episode(display, path, seed=1)  # a second session continues the file
    assert "episode 2: success" in out
    both = common.load_demos(path, dim=12)
    assert len(both) == 2 and np.array_equal(both[0], first[0])
