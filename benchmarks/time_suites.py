"""Times the two test suites and writes benchmarks/suites.json, which the docs build reads (the README's "the
quick tests: ... on 2 cores", benchmarks/README.md's sentence), and pytest.ini's line that states the times:

    python benchmarks/time_suites.py --fresh   # as CI runs them: a fresh clone of this checkout's last
                                               # commit, a new virtual environment, the install timed
    python benchmarks/time_suites.py           # in this checkout, after `pip install -r requirements.txt`

Each suite is `python -m pytest -q` (the quick one, the README's test command) and `python -m pytest -q -m slow`,
timed from outside (pytest's own time leaves out its start). Run it with nothing else on the machine.
"""

import argparse
import contextlib
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = Path(__file__).resolve().parent / "suites.json"
PYTEST_INI = ROOT / "pytest.ini"


def run(root, python, *marks):
    start = time.perf_counter()
    out = subprocess.run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider", *marks], cwd=root,
                         capture_output=True, text=True)
    seconds = time.perf_counter() - start
    tail = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    if out.returncode != 0:
        raise SystemExit(f"error: python -m pytest {' '.join(marks)} failed: {tail}")
    counts = {kind: int(n) for n, kind in re.findall(r"(\d+) (passed|skipped|xfailed)", tail)}
    return {"seconds": round(seconds, 1), **counts}


@contextlib.contextmanager
def fresh():
    """A clone of HEAD, a new venv of this interpreter, the install timed: what .ci/run does before the tests.

    Both are removed afterwards, whatever happens: a venv with torch is about 5 GB, and a few left behind
    fill the disk.
    """
    with tempfile.TemporaryDirectory(prefix="suites-") as tmp:
        clone, venv = Path(tmp) / "clone", Path(tmp) / "venv"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        python = str(venv / ("Scripts" if os.name == "nt" else "bin") / "python")
        start = time.perf_counter()
        pip_install = [python, "-m", "pip", "install", "-q"]
        subprocess.run([*pip_install, "--upgrade", "pip"], check=True)
        subprocess.run([*pip_install, "-r", "requirements.txt"], cwd=clone, check=True)
        yield clone, python, round(time.perf_counter() - start)


def duration(seconds):
    seconds = round(seconds)
    return f"{seconds} s" if seconds < 60 else f"{seconds // 60} min {seconds % 60} s"


def counted(suite):
    return ", ".join(f"{suite[k]} {k}" for k in ("passed", "skipped", "xfailed") if suite.get(k))


def statement(results):
    """The sentence pytest.ini and benchmarks/README.md carry, from the measurement."""
    quick, slow = results["quick"], results["slow"]
    where = "a fresh clone, its install included" if "install_seconds" in results else "this checkout"
    text = (f"measured by `python benchmarks/time_suites.py{' --fresh' if 'install_seconds' in results else ''}` "
            f"({where}; {results['cores']} cores, Python {results['python']}): the quick suite "
            f"{duration(quick['seconds'])} ({counted(quick)}), the slow suite {duration(slow['seconds'])} "
            f"({counted(slow)})")
    if "install_seconds" in results:
        total = results["install_seconds"] + quick["seconds"] + slow["seconds"]
        text += f", the install {duration(results['install_seconds'])}: {duration(total)} the three"
    return text + "."


def rewrite(results):
    """pytest.ini's `# measured ...` line."""
    text = statement(results)
    # the statement written before: its `# measured` line and the `#   ` lines that continue it
    lines = re.sub(r"^# measured.*\n(?:#   .*\n)*", "", PYTEST_INI.read_text(), flags=re.M).splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("addopts"))
    lines[at:at] = textwrap.wrap(text, 108, initial_indent="# ", subsequent_indent="#   ", break_on_hyphens=False,
                                 break_long_words=False)
    write(PYTEST_INI, "\n".join(lines) + "\n")  # benchmarks/README.md: the docs build, from suites.json


def write(path, text):
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fresh", action="store_true", help="a fresh clone of HEAD and a new venv, as CI has")
    args = parser.parse_args()
    here = contextlib.nullcontext((ROOT, sys.executable, None))  # this checkout, this interpreter, no install
    with fresh() if args.fresh else here as (root, python, install):
        results = {"quick": run(root, python), "slow": run(root, python, "-m", "slow"),
                   "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                   "python": platform.python_version()}
    if install is not None:
        results["install_seconds"] = install
    write(OUT, json.dumps(results, indent=1) + "\n")
    rewrite(results)
    print(json.dumps(results, indent=1))
    print(statement(results))


if __name__ == "__main__":
    main()
