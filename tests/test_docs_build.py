"""The docs build (docs/build.py): each page made from its source in docs/source/ and the run files is the page
committed, a changed run file changes the page, and a measured number typed by hand into a source is red."""

import importlib.util
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("build", ROOT / "docs" / "build.py")
build = importlib.util.module_from_spec(spec)
spec.loader.exec_module(build)


@pytest.mark.parametrize("name", sorted(build.PAGES))
def test_every_page_is_what_the_docs_build_makes_of_the_run_files(name):
    made = build.build((build.SOURCES / name).read_text())
    assert made == build.PAGES[name].read_text(), f"{name}: run `python docs/build.py`, then commit the page"


@pytest.mark.parametrize("name", sorted(build.PAGES))
def test_no_measured_number_is_typed_by_hand_into_a_source(name):
    assert build.typed_numbers((build.SOURCES / name).read_text()) == []


def test_a_number_typed_into_a_sentence_or_a_field_written_out_is_red():
    source = (build.SOURCES / "README.md").read_text()
    assert build.typed_numbers(source + "\nThe proposed reward reached 0.123 in seed 2, in 3 min.\n") == [
        "0.123", "3 min"]
    field = '{{ score("reacher", "gaifo", 3) }}'
    assert field in source
    written_out = source.replace(field, build.build(field))  # "0.168 ± 0.111", typed
    assert len(build.typed_numbers(written_out)) == 2


@pytest.mark.parametrize("name", sorted(build.PAGES))
def test_no_comparison_of_results_is_typed_by_hand_into_a_source(name):
    """A word that ranks results ("best", "beats", "faster", "in every seed", "from step ... on") stands only in
    a field, written from the runs, or in a phrase of build.PHRASES (the paper's claims, the method's terms)."""
    assert build.typed_comparisons((build.SOURCES / name).read_text()) == []


def test_a_comparison_typed_into_a_sentence_is_red():
    source = (build.SOURCES / "state_only.md").read_text()
    typed = source + "\nBCO is the best curve, faster than GAIfO in every seed and ahead from its first evaluation on.\n"
    assert len(build.typed_comparisons(typed)) == 5  # best, faster, in every seed, ahead, from ... on
    counted = source + "\nBCO moves Mario in one seed of two; GAIfO, in both seeds, at most evaluations, not past it.\n"
    assert len(build.typed_comparisons(counted)) == 4  # a count of seeds or evaluations, typed
    assert build.typed_comparisons("A bird that is never flapping, on seeds never used in training.") == []


def test_a_changed_run_file_changes_the_built_page(tmp_path):
    """The README's Reacher row reads the runs' metrics.csv: seed 1's final distance of `proposed` changed
    there, the built page quotes the new mean and interval, and differs from the committed one."""
    docs = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", docs, ignore=shutil.ignore_patterns("*.png", "*.gif", "tensorboard"))
    metrics = docs / "runs" / "reacher" / "proposed" / "seed1" / "metrics.csv"
    *rows, last = metrics.read_text().splitlines()
    step, score, *rest = last.split(",")
    metrics.write_text("\n".join([*rows, ",".join([step, "0.5", *rest])]) + "\n")
    data = build.Data(docs)
    page = build.build((build.SOURCES / "README.md").read_text(), data)
    assert f"proposed {data.score('reacher', 'proposed', 3)}, dense" in page
    assert data.score("reacher", "proposed", 3) != build.Data().score("reacher", "proposed", 3)
    assert page != build.PAGES["README.md"].read_text()


def test_a_missing_value_stops_the_build_with_its_file():
    with pytest.raises(ValueError, match="docs/runs/reacher/nothing: no finished run"):
        build.build('{{ score("reacher", "nothing", 3) }}')
    with pytest.raises(ValueError, match="docs/overview.md: no table cell in row 'nobody'"):
        build.build('{{ iqm("nobody") }}')


@pytest.mark.parametrize("script", ["reacher", "mover", "flappy", "mario"])
def test_each_scripts_gaifo_penalty_weight_is_the_one_its_measurement_chose(script):
    """benchmarks/gaifo_penalty.py measures D's held-out AUC by the penalty's weight and chooses one per task;
    the script's --gaifo-gp default is that weight, and it is the largest that keeps D separating."""
    measured = build.json.loads((ROOT / "benchmarks" / "gaifo_penalty.json").read_text())[script]
    separating = [float(w) for w, auc in measured["auc"].items() if auc >= 0.95]
    assert measured["chosen"] == max(separating or [float(max(measured["auc"], key=measured["auc"].get))])
    text = (ROOT / f"{script}.py").read_text()  # mario.py imports only on Python 3.13: its source is read
    assert f"    gaifo_gp: float = {measured['chosen']!r}\n" in text


def test_pytest_ini_and_the_benchmarks_page_state_the_suite_times_that_time_suites_measured():
    """benchmarks/time_suites.py writes suites.json and, from it, pytest.ini's sentence; the docs build writes
    benchmarks/README.md's: a time typed there by hand, or a suites.json measured again without them, is red."""
    spec = importlib.util.spec_from_file_location("time_suites", ROOT / "benchmarks" / "time_suites.py")
    time_suites = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(time_suites)
    sentence = time_suites.statement(__import__("json").loads(time_suites.OUT.read_text()))
    ini = " ".join(line.lstrip("# ").strip() for line in time_suites.PYTEST_INI.read_text().splitlines()
                   if line.startswith("#"))
    assert sentence in ini, "run `python benchmarks/time_suites.py --fresh`, then commit pytest.ini"
    assert sentence[0].upper() + sentence[1:] in (ROOT / "benchmarks" / "README.md").read_text().splitlines()



def test_a_ranking_in_words_follows_the_runs(tmp_path):
    """The Mover's best state-only curve and the contrast's place are written from the runs, not typed: the
    best curve's runs made to end at 0 in a copy, the README's Mover row names another as best."""
    curves = ["proposed", "proposed_pos", "contrast", "gaifo", "bco"]
    best = build.Data().ranked("mover", curves)[0]
    docs = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", docs, ignore=shutil.ignore_patterns("*.png", "*.gif", "tensorboard"))
    for metrics in (docs / "runs" / "mover" / best).glob("seed*/metrics.csv"):
        header, *rows = metrics.read_text().splitlines()
        rows = [",".join([row.split(",")[0], "0", *row.split(",")[2:]]) for row in rows]
        metrics.write_text("\n".join([header, *rows]) + "\n")
    data = build.Data(docs)
    assert data.ranked("mover", curves)[0] != best and data.place("mover", best, curves) != "first"
    row = next(line for line in build.build((build.SOURCES / "README.md").read_text(), data).splitlines()
               if line.startswith("| [Mover"))
    now = data.ranked("mover", curves)[0]
    assert row.endswith(f"| {data.label('mover', now)}, {data.score('mover', now, 2)} |"), row
    page = build.build((build.SOURCES / "mover.md").read_text(), data)
    assert f"first of them, {data.label('mover', now)}," in page  # "What stops ...", or "... is at the goal"
    assert f"first of them, {data.label('mover', best)}," in build.PAGES["mover.md"].read_text()
