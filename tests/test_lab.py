"""docs/lab.md cannot rot: each exercise's command runs at its smoke size (--preset smoke in place of --preset
lab, with the lab preset's curves), its edit of a script is applied first where it has one, and the files
the handout tells the student to look at are written. docs/lab_answers.md's numbers are those of the
committed reference outputs (docs/runs/*_lab*/, docs/make_lab_reference.py)."""

import importlib
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import HAVE_GAME

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("make_lab_reference", ROOT / "docs" / "make_lab_reference.py")
make_lab_reference = importlib.util.module_from_spec(spec)
spec.loader.exec_module(make_lab_reference)
EXERCISES = make_lab_reference.exercises()
ANSWERS = (ROOT / "docs" / "lab_answers.md").read_text()
NUMBER = re.compile(r"[−-]?\d+\.\d{2,}(?:e-?\d+)?")


def test_the_handout_has_five_to_seven_exercises_each_with_a_command_a_file_and_an_answer():
    exercises = [e for e in EXERCISES if e[0] != "teacher"]
    assert 5 <= len(exercises) <= 7
    for title, commands, files, _ in exercises:
        assert commands and files, title
    assert "<details>" not in (ROOT / "docs" / "lab.md").read_text()  # the answers stand apart
    assert [f"## Exercise {k}" for k in range(1, len(exercises) + 1)] == re.findall(r"^## Exercise \d+", ANSWERS,
                                                                                    flags=re.M)


def test_every_experiment_the_handout_runs_has_its_reference_outputs():
    for title, commands, _, _ in EXERCISES:
        for command in commands:
            folder = ROOT / "docs" / "runs" / make_lab_reference.experiment(command)
            assert f"python {command}\n" in (folder / "command.txt").read_text(), (title, command)


def reference_numbers():
    """Every number of the committed runs' summaries, reward analyses and metrics."""
    found = set()
    for pattern in ("*/summary.md", "*/reward_analysis.md", "*/*/seed*/metrics.csv"):
        for path in (ROOT / "docs" / "runs").glob(pattern):
            found |= {float(v) for v in re.findall(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?", path.read_text())}
    return found


def is_one_of(token, numbers):
    """Whether a number as a page prints it is one of `numbers` at the precision printed."""
    value = float(token.replace("−", "-"))
    decimals = len(token.split(".")[1].split("e")[0])
    if "e" in token:  # in scientific notation: the same digits
        return any(abs(v - value) <= abs(value) * 10 ** -decimals for v in numbers)
    return any(abs(v - value) <= 0.5 * 10 ** -decimals + 1e-12 for v in numbers)


def test_every_number_of_the_answers_is_one_of_the_reference_outputs_at_its_precision():
    """A changed reference output (a changed script, another CPU) fails here until the answers say it."""
    numbers = reference_numbers()
    answers = ANSWERS.split("\n## Exercise 1")[1]  # the tolerance section quotes another CPU's runs
    stray = [token for token in NUMBER.findall(answers) if not is_one_of(token, numbers)]
    assert not stray, stray


def test_the_handout_holds_no_answer_and_the_instructors_page_links_it():
    """lab.md names no answer: no link to the instructor's page or to the reference outputs, and no number
    of a run but the commands' times; the instructor's page links the handout."""
    source = (ROOT / "docs" / "source" / "lab.md").read_text()
    assert "lab_answers" not in source and not re.search(r"runs/\w+_lab", source.replace("`runs/", "`"))
    assert set(re.findall(r"\{\{\s*(\w+)\(", source)) <= {"lab_time"}
    assert "](lab.md)" in ANSWERS


@pytest.mark.slow
@pytest.mark.parametrize("title, commands, files, edit", EXERCISES, ids=[e[0][:40] for e in EXERCISES])
def test_each_exercise_runs_at_its_smoke_size(title, commands, files, edit, tmp_path):
    if any(command.startswith("mario.py") for command in commands) and not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    tree = tmp_path / "tree"
    make_lab_reference.scratch_tree(tree, edit)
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
