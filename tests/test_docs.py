"""The README and the docs a reader follows: short enough to read, every link lands, nothing points outside."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def anchors(page):
    """GitHub's anchors of a page's headings: lower case, punctuation dropped, spaces to hyphens."""
    heads = re.findall(r"^#+ (.*)$", page.read_text(), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


def test_the_readme_fits_in_15_kb():
    assert len((ROOT / "README.md").read_bytes()) <= 15_000


def test_every_relative_link_lands_on_a_file_and_heading():
    broken = []
    for page in PAGES:
        for target in LINK.findall(page.read_text()):
            if target.startswith(("http://", "https://", "mailto:")):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, broken


def test_nothing_in_the_repository_points_outside_it():
    files = [p for p in ROOT.rglob("*") if p.is_file() and p.suffix in {".md", ".py", ".txt", ".ini"}
             and not any(part.startswith(".") or part in {"runs", "__pycache__"} for part in p.relative_to(ROOT).parts)]
    outside = re.compile(r"\.\./shared|/work/|/root/|shared/notes")
    hits = [f"{p.relative_to(ROOT)}:{n}" for p in files for n, line in enumerate(p.read_text().splitlines(), 1)
            if outside.search(line) and p.name != "test_docs.py"]
    assert not hits, hits


FIGURES = sorted(p.parent.name for p in (ROOT / "docs" / "runs").glob("*/summary.md")
                 if any(p.parent.glob("*/seed*/metrics.csv")))  # a summary without its runs: not redrawn


def redraw_command(name):
    """The command that redraws docs/runs/<name>/ with --plot-only: the training command of its command.txt
    (a lab reference's), or its script with the seeds of its runs (a default figure's)."""
    folder = ROOT / "docs" / "runs" / name
    if (folder / "command.txt").exists():
        lines = (folder / "command.txt").read_text().splitlines()
        return [c for c in lines if "--plot-reward" not in c][0].split()[1:]
    seeds = sorted({p.name[4:] for p in folder.glob("*/seed*")}, key=int)
    return [(folder / "script.txt").read_text(), "--seeds", *seeds]


@pytest.mark.slow
@pytest.mark.parametrize("name", FIGURES)
def test_a_docs_figure_is_redrawn_from_its_runs_without_training(tmp_path, capsys, name):
    """docs/runs/<experiment>/ holds each run's metrics.csv and config.json: --plot-only gives the summary
    the docs show, to the byte, and trains nothing (the script's main, in this process: no interpreter to
    start and import torch again)."""
    import importlib
    import shutil

    from conftest import HAVE_GAME

    script, *argv = redraw_command(name)
    if script == "mario.py" and not HAVE_GAME:
        pytest.skip("gym-super-mario-bros >= 9 (Python 3.13 or newer) is not installed")
    import runs

    module = importlib.import_module(script.removesuffix(".py"))
    shutil.copytree(ROOT / "docs" / "runs" / name, tmp_path / name)
    module.main(runs.cli(module.Args, module.PRESETS, module.__doc__,
                         argv=[*argv, "--plot-only", "--run-dir", str(tmp_path)]))
    made = (tmp_path / name / "summary.md").read_text()
    assert made == (ROOT / "docs" / "runs" / name / "summary.md").read_text()
    assert "trained on" not in capsys.readouterr().out and not (tmp_path / "cache").exists()


SUMMARIES = sorted((ROOT / "docs").glob("runs/*/summary.md"))
SUMMARY_ROW = re.compile(r"^\| ([^|]+) \| (-?\d+\.\d+) ± (\d+\.\d+) \|", flags=re.M)
QUOTED = re.compile(r"(?<![\d.])(-?\d+(?:\.\d+)?) ± (\d+(?:\.\d+)?)(?![\d.])")


def at_precision(printed, like):
    """A summary's printed number as a page may quote it at fewer decimals: `like` when the two agree to
    within half a unit of the quote's last digit and half of the summary's (the docs build rounds the
    unrounded mean, so 0.1495 of a summary may be quoted 0.149 or 0.150), else the number rounded."""
    from decimal import ROUND_HALF_EVEN, Decimal

    decimals = len(like.partition(".")[2])
    printed_decimals = len(printed.partition(".")[2])
    tolerance = Decimal(5).scaleb(-decimals - 1) + Decimal(5).scaleb(-printed_decimals - 1)
    if abs(Decimal(printed) - Decimal(like)) <= tolerance:
        return like
    return str(Decimal(printed).quantize(Decimal(1).scaleb(-decimals), rounding=ROUND_HALF_EVEN))


def test_every_result_a_page_quotes_is_a_row_of_a_committed_summary():
    """Each 'mean ± interval' in the README and docs/ is the final score of a curve in a committed summary.md,
    at the precision the page prints it: a changed result fails here until the pages say the new one."""
    rows = [(m, c) for path in SUMMARIES for _, m, c in SUMMARY_ROW.findall(path.read_text())]
    assert len(rows) > 30
    stray = []
    for page in PAGES:
        if page in SUMMARIES:
            continue
        for n, line in enumerate(page.read_text().splitlines(), 1):
            for mean, ci in QUOTED.findall(line):
                if not any(at_precision(m, mean) == mean and at_precision(c, ci) == ci for m, c in rows):
                    stray.append(f"{page.relative_to(ROOT)}:{n}: {mean} ± {ci}")
    assert not stray, stray


def test_the_readmes_across_task_numbers_are_those_of_docs_overview():
    """The README's across-task verdict is docs/overview.md's (docs/overview.py writes it from the runs), and
    its numbers are those of the overview's table."""
    readme = (ROOT / "README.md").read_text()
    overview = (ROOT / "docs" / "overview.md").read_text()
    (verdict,) = [line for line in overview.splitlines() if line.startswith("**The verdict.**")]
    assert verdict in readme.split("**Across the four tasks**")[1]
    quoted = re.findall(r"\b\d\.\d{2,3}\b", verdict)
    table = re.findall(r"^\| (.+?) \| (\d\.\d{3}) \((\d\.\d{3}) to (\d\.\d{3})\) \| (\d\.\d{2}|—)(?: \((\d\.\d{2}) to "
                       r"(\d\.\d{2})\))?", overview, flags=re.M)
    values = {v for row in table for v in row[1:] if v}
    assert len(quoted) >= 5 and set(quoted) <= values, (quoted, values)
