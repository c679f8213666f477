"""The lab's reference outputs, docs/runs/<experiment>_lab*/, that docs/lab_answers.md quotes.

    python docs/make_lab_reference.py [--python313 PATH] [--only EXERCISE ...]

Each command of docs/lab.md's exercises (and of its teacher's notes) runs from nothing in a scratch copy of the
scripts, with the exercise's edit applied where it has one; then the files a student compares theirs with are
copied into docs/runs/<experiment>/: figure.png, summary.md, reward_analysis.md and its picture, each run's
metrics.csv and config.json, and command.txt (the commands, which tests/test_docs.py replays with
--plot-only). Mario's exercise needs Python 3.13 (--python313; without it, it is left as it is).
"""

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HANDOUT = ROOT / "docs" / "lab.md"
INSTRUCTOR = ROOT / "docs" / "lab_answers.md"  # its teacher's notes name the Mover's command
TIMES = ROOT / "docs" / "runs" / "lab_times.json"
SCRIPTS = ("reacher.py", "mover.py", "flappy.py", "mario.py", "common.py", "runs.py", "plots.py")
KEPT = ("figure.png", "summary.md", "reward_analysis.md", "reward_maps.png", "reward_series.png", "script.txt")


def exercises(text=None):
    """(title, commands, files to look at, (script, old line, new line) or None) of each '## Exercise' of
    the handout, and of the instructor page's teacher's notes (title 'teacher'). A command is a line
    'python X.py ...' (or '.venv313/bin/python X.py ...')."""
    text = text if text is not None else HANDOUT.read_text()
    given = text
    found = []
    for part in text.split("\n## Exercise ")[1:]:
        title = part.splitlines()[0]
        body = part.split("\n## ")[0]
        commands = re.findall(r"^(?:\.venv313/bin/)?python (\S+\.py .*)$", body, flags=re.M)
        files = re.findall(r"`(runs/[^`]+\.(?:png|md|csv))`", body)
        edit = re.search(r"In `(\w+\.py)`, replace\n+```python\n(.*?)\n```\n+with\n+```python\n(.*?)\n```", body,
                         flags=re.S)
        found.append((title, commands, files, edit.groups() if edit else None))
    notes = INSTRUCTOR.read_text() if "\n## For the teacher" not in given else given
    teacher = notes.split("\n## For the teacher")[1].split("\n## ")[0] if "\n## For the teacher" in notes else ""
    commands = re.findall(r"`python (\S+\.py --preset lab[^`]*)`", teacher)
    if commands:
        found.append(("teacher", commands, [], None))
    return found


def experiment(command):
    """The experiment folder a lab command writes: its --exp-name, or <script>_lab."""
    argv = command.split("#")[0].split()
    if "--exp-name" in argv:
        return argv[argv.index("--exp-name") + 1]
    return argv[0].removesuffix(".py") + "_lab"


def scratch_tree(folder, edit):
    folder.mkdir(parents=True)
    for name in SCRIPTS:
        shutil.copy(ROOT / name, folder / name)
    if edit:
        script, old, new = edit
        text = (folder / script).read_text()
        if text.count(old) != 1:
            raise SystemExit(f"error: the line to replace is not in {script} once: {old!r}")
        (folder / script).write_text(text.replace(old, new))


def edit_note(edit):
    """edit.txt of an exercise's reference outputs: the edit of the script that made them."""
    script, old, new = edit
    return f"These outputs were made with one line of {script} replaced:\n\n{old}\n\nby\n\n{new}\n"


def keep(run_dir, name, commands, edit=None):
    """Copy an experiment's reference files into docs/runs/<name>/ (anew), with its edit.txt where the
    exercise edits a script."""
    source = run_dir / name
    dest = ROOT / "docs" / "runs" / name
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for kept in KEPT:
        if (source / kept).exists():
            shutil.copy(source / kept, dest / kept)
    for path in source.glob("*/seed*/"):
        for kept in ("metrics.csv", "config.json"):
            if (path / kept).exists():
                (dest / path.relative_to(source)).mkdir(parents=True, exist_ok=True)
                shutil.copy(path / kept, dest / path.relative_to(source) / kept)
    (dest / "command.txt").write_text("".join(f"python {c}\n" for c in commands))
    if edit:
        (dest / "edit.txt").write_text(edit_note(edit))
    print(f"wrote {dest.relative_to(ROOT)}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--python313", default=None, help="a Python 3.13 with the game, for mario.py")
    parser.add_argument("--only", nargs="*", default=None, help="exercise titles' first words (default: all)")
    parser.add_argument("--times-only", action="store_true", help="measure the commands' times, keep no output")
    opts = parser.parse_args()
    written = {}  # experiment -> the commands that wrote it, in order
    times = json.loads(TIMES.read_text()) if TIMES.exists() else {}  # command -> its wall time from nothing, s
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "runs"  # one for every exercise, as a student's checkout: the cache is shared
        for k, (_, _, _, edit) in enumerate(exercises()):  # every copy first: the scripts as they are now
            scratch_tree(Path(tmp) / f"tree{k}", edit)
        for k, (title, commands, _, edit) in enumerate(exercises()):
            if opts.only and not any(title.startswith(word) for word in opts.only):
                continue
            python = opts.python313 if any(c.startswith("mario.py") for c in commands) else sys.executable
            if python is None:
                print(f"{title}: no --python313, left as it is")
                continue
            tree = Path(tmp) / f"tree{k}"
            for command in commands:
                argv = command.split("#")[0].split()
                print(f"python {command}", flush=True)
                start = time.perf_counter()
                subprocess.run([python, *argv, "--run-dir", str(run_dir)], cwd=tree, check=True)
                times[command.split("#")[0].strip()] = round(time.perf_counter() - start, 1)
                written.setdefault(experiment(command), ([], edit))[0].append(command)
        for name, (commands, edit) in written.items():
            if not opts.times_only:
                keep(run_dir, name, commands, edit)
    TIMES.write_text(json.dumps(times, indent=1) + "\n")
    print(f"wrote {TIMES.relative_to(ROOT)}")

if __name__ == "__main__":
    main()
