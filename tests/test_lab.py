"""docs/lab.md cannot rot: each exercise's command runs at its smoke size (--preset smoke in place of --preset
lab, with the lab preset's curves), its edit of a script is applied first where it has one, and the files
the handout tells the student to look at are written."""

import importlib
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import HAVE_GAME

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
HANDOUT = (ROOT / "docs" / "lab.md").read_text()
SCRIPTS = ("reacher.py", "mover.py", "flappy.py", "mario.py", "common.py", "runner.py")


def exercises():
    """(title, commands, files to look at, (script, old line, new line) or None) for each '## Exercise'."""
    found = []
    for part in HANDOUT.split("\n## Exercise ")[1:]:
        title = part.splitlines()[0]
        body = part.split("<details>")[0]  # the teacher's answer is not an instruction
        commands = re.findall(r"^python (\S+\.py .*)$", body, flags=re.M)
        files = re.findall(r"`(runs/[^`]+\.(?:png|md|csv))`", body)
        edit = re.search(r"In `(\w+\.py)`, replace\n+```python\n(.*?)\n```\n+with\n+```python\n(.*?)\n```", body,
                         flags=re.S)
        found.append((title, commands, files, edit.groups() if edit else None))
    return found


def test_the_handout_has_five_or_six_exercises_each_with_a_command_a_file_and_an_answer():
    assert 5 <= len(exercises()) <= 7
    for title, commands, files, _ in exercises():
        assert commands and files, title
    assert HANDOUT.count("<details><summary>Answer") == len(exercises())


@pytest.mark.parametrize("title, commands, files, edit", exercises(), ids=[e[0][:40] for e in exercises()])
def test_each_exercise_runs_at_its_smoke_size(title, commands, files, edit, tmp_path):
    if any(command.startswith("mario.py") for command in commands) and not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    tree = tmp_path / "tree"
    tree.mkdir()
    for name in SCRIPTS:
        shutil.copy(ROOT / name, tree / name)
    if edit:
        script, old, new = edit
        text = (tree / script).read_text()
        assert text.count(old) == 1, f"{title}: the line to replace is not in {script} once"
        (tree / script).write_text(text.replace(old, new))
    for command in commands:
        argv = command.split("#")[0].split()
        assert "--preset" in argv and argv[argv.index("--preset") + 1] == "lab", command
        argv[argv.index("--preset") + 1] = "smoke"
        lab_curves = importlib.import_module(argv[0].removesuffix(".py")).PRESETS["lab"].get("rewards")
        if lab_curves and "--rewards" not in argv:  # the smoke preset's are every curve: the lab's ones only
            argv += ["--rewards", *lab_curves]
        out = subprocess.run([sys.executable, *argv, "--workers", "1"], cwd=tree, capture_output=True, text=True,
                             timeout=600)
        assert out.returncode == 0, f"{command}\n{out.stderr[-2000:]}"
    for name in files:
        path = tree / re.sub(r"^runs/(\w+?)_lab/", r"runs/\1_smoke/", name)
        assert path.is_file() and path.stat().st_size > 0, f"{title}: {name} was not written"
