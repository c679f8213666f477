"""Times the two test suites in this checkout and writes benchmarks/suites.json, which the docs build reads
(the README's "the quick tests: ... on 2 cores"):

    python benchmarks/time_suites.py     # in a fresh clone, after `pip install -r requirements.txt`

Each suite is `python -m pytest -q` (the quick one, the README's test command) and `python -m pytest -q -m slow`,
timed from outside (pytest's own time leaves out its start). Run it with nothing else on the machine.
"""

import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = Path(__file__).resolve().parent / "suites.json"


def run(*marks):
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *marks], cwd=ROOT,
                         capture_output=True, text=True)
    seconds = time.perf_counter() - start
    tail = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    if out.returncode != 0:
        raise SystemExit(f"error: python -m pytest {' '.join(marks)} failed: {tail}")
    counts = {kind: int(n) for n, kind in re.findall(r"(\d+) (passed|skipped|xfailed)", tail)}
    return {"seconds": round(seconds, 1), **counts}


def main():
    results = {"quick": run(), "slow": run("-m", "slow"), "cpu": platform.processor() or platform.machine(),
               "cores": os.cpu_count(), "python": platform.python_version()}
    tmp = OUT.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, OUT)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
