"""The docs build: each page a student reads is made from its source in docs/source/, with every measured
number filled in from the run files (docs/runs/, docs/overview.md, the summaries and reward analyses), so
that no number is typed by hand and none can drift from its files.

    python docs/build.py            # writes the pages
    python docs/build.py --check    # exit 1 (and the pages' names) where a page is not what the build makes

A source is Markdown with fields, `{{ score("reacher", "proposed", 3) }}`: a Python expression over
the functions below, which read the run files. tests/test_docs_build.py rebuilds every page and fails on any
difference, and fails on a measured number typed into a source's sentences (typed_numbers).
"""

import argparse
import importlib
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import plots  # noqa: E402

SOURCES = ROOT / "docs" / "source"
# source name -> the page it makes: README.md at the top, the others in docs/
PAGES = {p.name: ROOT / p.name if p.name == "README.md" else ROOT / "docs" / p.name
         for p in sorted(SOURCES.glob("*.md"))}
PAGES["benchmarks.md"] = ROOT / "benchmarks" / "README.md"  # the machine's facts, beside the benchmarks
FIELD = re.compile(r"\{\{(.+?)\}\}", flags=re.S)
PLACES = ["first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth"]


class Data:
    """The run files a page's numbers come from: docs/runs/ and the other files under docs/ (another
    folder in tests: a changed run file must change the page)."""

    def __init__(self, docs=ROOT / "docs", benchmarks=ROOT / "benchmarks"):
        self.docs = Path(docs)
        self.benchmarks = Path(benchmarks)

    def suite(self, name):
        """A test suite's wall time as benchmarks/time_suites.py measured it: '51 s', '12 min 44 s'."""
        seconds = round(json.loads((self.benchmarks / "suites.json").read_text())[name]["seconds"])
        return f"{seconds} s" if seconds < 60 else f"{seconds // 60} min {seconds % 60} s"

    def suites_sentence(self):
        """The test suites' times as benchmarks/time_suites.py states them (its `statement`), a sentence."""
        sys.path.insert(0, str(self.benchmarks))
        text = importlib.import_module("time_suites").statement(
            json.loads((self.benchmarks / "suites.json").read_text()))
        return text[0].upper() + text[1:]

    def speeds(self, exp):
        """A table of each curve's runs from their timing.csv (docs/runs/<exp>/): a run's last row is its mean
        steps/s over the run, and its steps over that its time."""
        rows = ["| curve | steps/s, each seed's run | minutes a run |", "|---|---|---|"]
        for label, curve in self.curves(exp).items():
            files = sorted((self.docs / "runs" / exp / curve).glob("seed*/timing.csv"),
                           key=lambda f: int(f.parent.name[4:]))
            last = [{k: v[-1] for k, v in plots.read_metrics(f).items()} for f in files]
            if last and all(np.isfinite(t["sps"]) for t in last):  # BCO's runs time no steps
                speeds = ", ".join(f"{t['sps']:.0f}" for t in last)
                minutes = [t["step"] / t["sps"] / 60 for t in last]
                rows.append(f"| {label} | {speeds} | {min(minutes):.0f}–{max(minutes):.0f} |")
        return "\n".join(rows)

    def lab_times(self):
        """The lab commands docs/runs/lab_times.json holds, in its order."""
        return list(json.loads((self.docs / "runs" / "lab_times.json").read_text()))

    def penalty(self):
        """GAIfO's gradient-penalty weights as benchmarks/gaifo_penalty.py measured them: a table of each task's
        held-out AUC of D by weight, and the weight its script uses."""
        measured = json.loads((self.benchmarks / "gaifo_penalty.json").read_text())
        weights = sorted({w for m in measured.values() for w in m["auc"]}, key=float, reverse=True)
        rows = ["| task | " + " | ".join(f"weight {float(w):g}" for w in weights) + " | the script's weight |",
                "|---" * (len(weights) + 2) + "|"]
        for task, m in measured.items():  # a weight below the first that separates is not tried: "—"
            aucs = [f"{m['auc'][w]:.3f}" if w in m["auc"] else "—" for w in weights]
            rows.append(f"| {task} | " + " | ".join(aucs) + f" | {m['chosen']:g} |")
        return "\n".join(rows)

    def chosen(self, task):
        """The penalty weight benchmarks/gaifo_penalty.py chose for a task."""
        return f"{json.loads((self.benchmarks / 'gaifo_penalty.json').read_text())[task]['chosen']:g}"

    def paid(self, task, seed, what, digits=1):
        """What a GAIfO run's D paid at its checkpoint (benchmarks/gaifo_reward.py): `what` one of its keys
        ("expert", "random play", "s_a to s_a", "agent (reward_mean)", "step", ...), seed an int."""
        value = json.loads((self.benchmarks / "gaifo_reward.json").read_text())[task][f"seed{seed}"][what]
        return f"{value:.{digits}f}" if isinstance(value, float) else str(value)

    def paid_below_end(self):
        """The tasks where, at every measured GAIfO checkpoint (benchmarks/gaifo_reward.py), D pays a step of
        the agent's own less than the absorbing state s_a, in words ('none' where none is): the tasks that
        have an end before the time limit."""
        measured = json.loads((self.benchmarks / "gaifo_reward.json").read_text())
        names = {"reacher": "the Reacher", "mover": "the Mover", "flappy": "Flappy Bird", "mario": "Mario"}
        tasks = [names[task] for task, seeds in measured.items()
                 if all("s_a to s_a" in v and v["agent (reward_mean)"] < v["s_a to s_a"] for v in seeds.values())]
        return ", ".join(tasks) or "none"

    def iqm(self, method):
        """A method's across-task IQM, from docs/overview.md (docs/overview.py writes it)."""
        return self.cell("overview.md", method, "IQM", 3)

    def verdict(self):
        """The across-task verdict in words, as docs/overview.py writes it in docs/overview.md."""
        return next(line for line in (self.docs / "overview.md").read_text().splitlines()
                    if line.startswith("**The verdict.**"))

    def poi(self, method):
        """The probability that a run of the method beats one of the paper's reward (docs/overview.md)."""
        return self.cell("overview.md", method, "P(method", 2)

    def finals(self, exp, curve):
        """The final score of each seed of a curve, from its metrics.csv files (as the figure reads them)."""
        finished = plots.gather_runs(self.docs / "runs" / exp, [curve])
        if curve not in finished:
            raise ValueError(f"docs/runs/{exp}/{curve}: no finished run")
        return finished[curve][1][:, -1]

    def score(self, exp, curve, digits):
        """'mean ± 95 % interval' of a curve's final scores across seeds, at `digits` decimals."""
        mean, ci = plots.mean_ci(self.finals(exp, curve))
        return f"{mean:.{digits}f} ± {ci:.{digits}f}"

    def versus(self, exp, a, b, digits=2, exp_b=None):
        """Curve a's final score against b's (of experiment exp_b where given), in words from their runs:
        'a ± i, above (below, level with) b ± j, the 95 % intervals apart (overlapping)'."""
        exp_b = exp_b or exp
        (mean_a, ci_a), (mean_b, ci_b) = (plots.mean_ci(self.finals(e, c)) for e, c in ((exp, a), (exp_b, b)))
        gap = round(mean_a - mean_b, 9)  # means of other seeds' sums: equal ones differ in the last bits
        side = "above" if gap > 0 else "below" if gap < 0 else "level with"
        apart = "apart" if abs(mean_a - mean_b) > ci_a + ci_b else "overlapping"
        return (f"{self.score(exp, a, digits)}, {side} {self.score(exp_b, b, digits)}, the 95 % intervals "
                f"{apart}")

    def holds(self, exp, a, b, lower_is_better=False):
        """Whether curve a ends ahead of b, in a word from their runs: yes (the 95 % intervals apart), not
        shown (ahead, the intervals overlapping), or no."""
        (mean_a, ci_a), (mean_b, ci_b) = (plots.mean_ci(self.finals(exp, curve)) for curve in (a, b))
        ahead = round(mean_a - mean_b, 9) * (-1 if lower_is_better else 1)
        if ahead <= 0:
            return "no"
        return "yes" if ahead > ci_a + ci_b else "not shown (ahead, inside the intervals)"

    def ranked(self, exp, curves, lower_is_better=False):
        """The curves, best mean final score first."""
        return sorted(curves, key=lambda c: self.finals(exp, c).mean() * (1 if lower_is_better else -1))

    def place(self, exp, curve, curves, lower_is_better=False):
        """A curve's place among `curves` by mean final score, in a word: 'first', 'second', ..."""
        return PLACES[self.ranked(exp, curves, lower_is_better).index(curve)]

    def best(self, exp, curves, lower_is_better=False):
        """The label of the curve of `curves` with the best mean final score."""
        return self.label(exp, self.ranked(exp, curves, lower_is_better)[0])

    def than(self, exp, a, b, better, worse, level="level with", lower_is_better=False):
        """The word of `better`, `worse` or `level` that says how curve a's mean final score stands to b's (b
        a curve of exp, or a number: a reference level)."""
        mean_a = self.finals(exp, a).mean()
        mean_b = b if isinstance(b, float) else self.finals(exp, b).mean()
        ahead = round(mean_a - mean_b, 9) * (-1 if lower_is_better else 1)
        return better if ahead > 0 else worse if ahead < 0 else level

    def apart(self, exp, a, b):
        """'apart' where the 95 % intervals of two curves' final scores do not overlap, else 'overlapping'."""
        (mean_a, ci_a), (mean_b, ci_b) = (plots.mean_ci(self.finals(exp, c)) for c in (a, b))
        return "apart" if abs(mean_a - mean_b) > ci_a + ci_b else "overlapping"

    def beside_level(self, summary, label, level, lower_is_better=False, name="doing nothing"):
        """How a curve of a summary without runs (docs/<summary>, its row `label`) ends against one of its
        reference levels, in words: better or worse than it, or inside its 95 % interval."""
        mean, ci = (float(number(self.cell(summary, label, "final score"), 6, k)) for k in (0, 1))
        value = float(re.search(rf"^- {re.escape(level)}: (\S+)$", (self.docs / summary).read_text(),
                                flags=re.M).group(1))
        if abs(mean - value) <= ci:
            return f"not distinguishable from {name} ({value:g}, inside its 95 % interval)"
        worse = (mean > value) == lower_is_better
        return f"{'worse' if worse else 'better'} than {name} ({value:g}, outside its 95 % interval)"

    def seeds_where(self, exp, a, b, lower_is_better=False):
        """In how many seeds curve a ends ahead of curve b (seed by seed), or of a number b: 'in every seed', 'in 2 of 3
        seeds', 'in no seed'."""
        ahead = (self.finals(exp, a) - (b if isinstance(b, float) else self.finals(exp, b))) * (
            -1 if lower_is_better else 1) > 0
        if ahead.all():
            return "in every seed"
        return f"in {ahead.sum()} of {len(ahead)} seeds" if ahead.any() else "in no seed"

    def ahead_from(self, exp, a, others, lower_is_better=False, seed=None):
        """From which evaluation on curve a's mean score (or one seed's) is ahead of each of `others` at every
        later evaluation: 'from its first evaluation on', 'from step 8000 on', or 'at no evaluation to
        the end'."""
        runs = plots.gather_runs(self.docs / "runs" / exp, [a, *others])
        steps = runs[a][0]
        scores = {c: runs[c][1].mean(0) if seed is None else runs[c][1][seed - 1] for c in runs}
        sign = -1 if lower_is_better else 1
        ahead = np.all([(scores[a] - scores[c]) * sign > 0 for c in others], axis=0)
        start = len(ahead) - np.argmin(ahead[::-1]) if not ahead.all() else 0
        if start == len(ahead):
            return "at no evaluation to the end"
        return "from its first evaluation on" if start == 0 else f"from step {int(steps[start])} on"

    def _first_at(self, exp, curve, goal):
        """Each seed's first evaluation index at a score of `goal` or above (len(steps) where it never is)."""
        scores = plots.gather_runs(self.docs / "runs" / exp, [curve])[curve][1]
        return np.array([np.argmax(seed >= goal) if (seed >= goal).any() else len(seed) for seed in scores])

    def first_to(self, exp, a, b, goal):
        """In how many seeds curve a reaches a score of `goal` at an earlier evaluation than curve b, seed by
        seed: 'in every seed', 'in 1 of 3 seeds', 'in no seed'."""
        sooner = self._first_at(exp, a, goal) < self._first_at(exp, b, goal)
        if sooner.all():
            return "in every seed"
        return f"in {sooner.sum()} of {len(sooner)} seeds" if sooner.any() else "in no seed"

    def sooner(self, exp, a, b, goal):
        """Whether curve a reaches `goal` before curve b, in a word: yes (in every seed), no (in none), or in
        how many seeds."""
        return {"in every seed": "yes", "in no seed": "no"}.get(self.first_to(exp, a, b, goal),
                                                                 self.first_to(exp, a, b, goal))

    def share_at(self, exp, curve, goal, seed):
        """How many of one seed's evaluations score `goal` or above: '9 of 11'."""
        scores = self.at_steps(exp, curve, seed)
        return f"{(scores >= goal).sum()} of {len(scores)}"

    def at_steps(self, exp, curve, seed):
        """One seed's score at each evaluation."""
        return plots.read_metrics(self.docs / "runs" / exp / curve / f"seed{seed}" / "metrics.csv")["score"]

    def evaluations_at(self, exp, curves, low, high=float("inf")):
        """'k of n': the evaluations after the first (step 0, before any training) of every seed of `curves`
        that score from `low` to `high`."""
        scores = np.concatenate([s[:, np.asarray(steps) > 0].ravel()
                                 for steps, s in plots.gather_runs(self.docs / "runs" / exp, curves).values()])
        return f"{((scores >= low) & (scores <= high)).sum()} of {len(scores)}"

    def highest(self, exp, curves):
        """The highest score of any evaluation of any seed of `curves`."""
        return f"{max(s.max() for _, s in plots.gather_runs(self.docs / 'runs' / exp, curves).values()):g}"

    def ending_at(self, exp, curves, goal):
        """The labels of the curves of `curves` whose every seed ends at `goal` or above ('none')."""
        return ", ".join(self.label(exp, c) for c in curves if (self.finals(exp, c) >= goal).all()) or "none"

    def place_at(self, exp, curve, curves, step, seed=1, lower_is_better=False):
        """A curve's place among `curves` by one seed's score at an evaluation step: 'first', 'last', ..."""
        order = sorted(curves, key=lambda c: self.at_step(exp, c, step, seed) * (1 if lower_is_better else -1))
        return "last" if order[-1] == curve else PLACES[order.index(curve)]

    def reaching(self, exp, curves, level):
        """The labels of the curves whose mean final score is at `level` or above ('none' where none is)."""
        return ", ".join(self.label(exp, c) for c in curves if self.finals(exp, c).mean() >= level) or "none"

    def solved_by(self, rows, level):
        """The rows (label, exp, curve) whose mean final score is at `level` or above, in a sentence; where
        none is, the sentence says that none of the rewards tried solves the task."""
        hits = [label for label, exp, curve in rows if self.finals(exp, curve).mean() >= level]
        if hits:
            return f"Rows at {level:g} or above: {', '.join(hits)}."
        return (f"Rows at {level:g} or above: none. So no hand-crafted reward tried here solves the task with "
                "the paper's DDPG: the figure compares rewards that each leave it unsolved.")

    def label(self, exp, curve):
        """A curve's name in the figure (the script's LABELS)."""
        return {c: label for label, c in self.curves(exp).items()}[curve]

    def final(self, exp, curve, digits, seed=None):
        """A curve's mean final score across seeds, or one seed's."""
        value = self.finals(exp, curve).mean() if seed is None else self.at_step(exp, curve, None, seed)
        return f"{value:.{digits}f}"

    def mean_at(self, exp, curve, step, digits):
        """A curve's mean score across seeds at one evaluation step."""
        steps, scores = plots.gather_runs(self.docs / "runs" / exp, [curve])[curve]
        return f"{scores[:, list(steps).index(step)].mean():.{digits}f}"

    def mean_over(self, exp, curve, first, digits):
        """A curve's mean score across seeds and its evaluations from step `first` on."""
        steps, scores = plots.gather_runs(self.docs / "runs" / exp, [curve])[curve]
        return f"{scores[:, np.asarray(steps) >= first].mean():.{digits}f}"

    def at_step(self, exp, curve, step, seed=1, column="score"):
        """A seed's score (or another column of its metrics.csv) at an evaluation step (None: its last)."""
        metrics = plots.read_metrics(self.docs / "runs" / exp / curve / f"seed{seed}" / "metrics.csv")
        return float(metrics[column][-1 if step is None else list(metrics["step"]).index(step)])

    def last(self, exp, curve, column, digits):
        """The mean across seeds of a metrics.csv column at the last evaluation (steps used, collisions)."""
        values = [plots.read_metrics(path)[column][-1]
                  for path in sorted((self.docs / "runs" / exp / curve).glob("seed*/metrics.csv"))]
        return f"{sum(values) / len(values):.{digits}f}"

    def videos(self, exp):
        """The expert videos' report of a Mario figure (videos.json): player, x reached, flag, frames."""
        return json.loads((self.docs / "runs" / exp / "videos.json").read_text())

    def level(self, exp, name, digits):
        """A reference level of a figure's summary.md ('- expert: 0.0000')."""
        text = (self.docs / "runs" / exp / "summary.md").read_text()
        return number(re.search(rf"^- {re.escape(name)}: (\S+)$", text, flags=re.M).group(1), digits)

    def cell(self, path, row, column, digits=None, k=0):
        """The cell of a Markdown table in docs/<path>: the row whose first cell starts with `row`, the
        column whose header starts with `column`; with `digits`, its k-th number at that many decimals."""
        lines = (self.docs / path).read_text().splitlines()
        for i, line in enumerate(lines):
            if not line.startswith("|") or i + 1 >= len(lines) or not lines[i + 1].startswith("|-"):
                continue
            header = cells(line)
            columns = [j for j, name in enumerate(header) if name.startswith(column)]
            for body in lines[i + 2:]:
                if not body.startswith("|"):
                    break
                if columns and cells(body)[0].startswith(row):
                    text = cells(body)[columns[0]]
                    return text if digits is None else number(text, digits, k)
        raise ValueError(f"docs/{path}: no table cell in row '{row}', column '{column}'")


    def curves(self, exp):
        """{label: curve} of an experiment's script (its LABELS, as its summary.md names the curves)."""
        script = (self.docs / "runs" / exp / "script.txt").read_text().removesuffix(".py")
        return {label: curve for curve, label in importlib.import_module(script).LABELS.items()}

    def results(self, exp, digits, path=None):
        """A figure's results as a page's table: each curve of its summary.md, its final score, mean ± 95 %
        interval at `digits` decimals from the runs' metrics.csv (the script's LABELS name the curves), and
        each seed's as the summary prints it. With `path`, a summary without runs (docs/<path>): its
        printed numbers."""
        lines = (self.docs / (path or f"runs/{exp}/summary.md")).read_text().splitlines()
        start = next(i for i, line in enumerate(lines) if line.startswith("| curve |"))
        curves = self.curves(exp) if path is None else {}
        rows = ["| curve | final score (mean ± 95 % interval) | per seed |", "|---|---|---|"]
        for line in lines[start + 2:]:
            if not line.startswith("|"):
                break
            label, final, _, *per_seed = cells(line)
            if path is None:
                final = self.score(exp, curves[label], digits)
            else:
                mean, _, ci = final.partition(" ± ")
                final = f"{number(mean, digits)} ± {number(ci, digits) if ci not in ('', '—') else '—'}"
            rows.append(f"| {label} | {final} | {(per_seed or [''])[0]} |")
        return "\n".join(rows)

    def state_only(self, exp, digits):
        """A figure's table of the state-only methods against its hand-crafted reward (summary.md's second
        table): each method's final score from its runs, and the first evaluation step at the goal, per
        seed, as the summary prints it; with the goal's line before it."""
        text = (self.docs / "runs" / exp / "summary.md").read_text()
        part = text.split("## The state-only methods against the hand-crafted reward")[1]
        curves = self.curves(exp)
        goal = next(line for line in part.splitlines() if line.startswith("Goal:"))
        header = ("| state-only method | final score (mean ± 95 % interval) | first step at the goal, per "
                  "seed |")
        rows = [goal, "", header, "|---|---|---|"]
        lines = part.splitlines()
        start = next(i for i, line in enumerate(lines) if line.startswith("| state-only method |"))
        for line in lines[start + 2:]:
            if not line.startswith("|"):
                break
            label, _, first, _ = cells(line)
            rows.append(f"| {label} | {self.score(exp, curves[label], digits)} | {first} |")
        return "\n".join(rows)

    def analysis(self, exp, row, column, digits=None, k=0):
        """A cell of an experiment's reward_analysis.md (cell)."""
        return self.cell(f"runs/{exp}/reward_analysis.md", row, column, digits, k)

    def _analysis_rows(self, exp, column):
        """{row label: its cells by column} of the table of an experiment's reward_analysis.md that has
        `column` (the ranking table: 'AUC expert > random')."""
        lines = (self.docs / "runs" / exp / "reward_analysis.md").read_text().splitlines()
        start = next(i for i, line in enumerate(lines) if line.startswith("|") and column in cells(line))
        header = cells(lines[start])
        rows = [cells(line) for line in lines[start + 2:] if line.startswith("|")]
        return {row[0]: dict(zip(header, row)) for row in rows}

    def analysis_place(self, exp, row, column="AUC expert > random"):
        """A reward form's place among the forms of a reward analysis by a column (highest first), in words:
        'first of the 6 forms'."""
        rows = self._analysis_rows(exp, column)
        order = sorted(rows, key=lambda label: -float(number(rows[label][column], 6)))
        label = next(label for label in order if label.startswith(row))
        return f"{PLACES[order.index(label)]} of the {len(order)} forms"

    def forms_above(self, exp, nothing):
        """The reward forms of a reward analysis that rank expert play above random play (AUC over 0.5) and
        pay it more than `nothing` (the do-nothing play's name in its table), by their names up to a comma."""
        rows = self._analysis_rows(exp, "AUC expert > random")
        above = [label.split(",")[0].split(":")[0] for label, row in rows.items()
                 if float(row["AUC expert > random"]) > 0.5
                 and float(row["expert mean"]) > float(row[f"{nothing} mean"])]
        return ", ".join(above) or "none"

    def lab_time(self, command):
        """A lab command's wall time from nothing on the reference CPU (docs/runs/lab_times.json, which
        docs/make_lab_reference.py measures): 'about 4 min', 'under a minute'."""
        seconds = json.loads((self.docs / "runs" / "lab_times.json").read_text())[command]
        return "under a minute" if seconds < 60 else f"about {round(seconds / 60)} min"

    def agents(self, exp, digits):
        """The trained agents of an experiment, as its page shows them: each curve's policy.gif of
        docs/runs/gifs_<exp>/ (seed 1 run again with the figure's settings and --gif, command.txt), its own
        run's final score beside the figure's seed 1."""
        folder = f"gifs_{exp}"
        command = (self.docs / "runs" / folder / "command.txt").read_text().strip()
        argv = command.split()
        curves = argv[argv.index("--rewards") + 1:]
        curves = curves[:next((i for i, a in enumerate(curves) if a.startswith("--")), len(curves))]
        rows = ["| " + " | ".join(self.label(exp, c) for c in curves) + " |", "|---" * len(curves) + "|",
                "| " + " | ".join(f"![{c}](runs/{folder}/{c}/seed1/policy.gif)" for c in curves) + " |",
                "| " + " | ".join(f"this run's final score {self.final(folder, c, digits)} (the figure's seed 1: "
                                  f"{self.final(exp, c, digits, seed=1)})" for c in curves) + " |"]
        return (f"`{command}`: seed 1 of each, run again with the figure's settings; the greedy policy after "
                "training, on the episodes that [benchmarks/README.md](../benchmarks/README.md#what-the-trained-"
                "agents-do---gif) names:\n\n" + "\n".join(rows))

    def after(self, path, line, label):
        """The number printed after `label` on the line of docs/<path> that starts with `line`."""
        text = next(t for t in (self.docs / path).read_text().splitlines() if t.startswith(line))
        found = re.search(re.escape(label) + r"[^\d−-]*([−-]?\d+(?:\.\d+)?(?:e[-+]?\d+)?)", text)
        if found is None:
            raise ValueError(f"docs/{path}: no number after '{label}' on its line '{line}...'")
        return found.group(1)


def cells(line):
    return [c.strip() for c in line.strip().strip("|").split("|")]


def number(text, digits, k=0):
    """The k-th number of a text at `digits` decimals (a minus sign as the page prints it)."""
    value = float(re.findall(r"[−-]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text)[k].replace("−", "-"))
    return f"{value:.{digits}f}".replace("-", "−") if value < 0 else f"{value:.{digits}f}"


def build(source, data=None):
    """The page a source makes: each field replaced by its expression's value over `data`."""
    data = data or Data()
    readers = ("score", "versus", "holds", "ranked", "place", "reaching", "label", "best", "than", "apart",
               "beside_level", "seeds_where", "evaluations_at", "highest", "ahead_from", "place_at", "first_to", "sooner", "analysis_place", "forms_above", "share_at", "ending_at", "lab_time", "agents", "solved_by", "mean_at", "paid_below_end", "final", "at_step",
               "level", "cell", "suite", "iqm", "poi", "verdict", "analysis", "after", "results", "last",
               "videos", "state_only", "penalty", "chosen", "paid", "suites_sentence", "speeds", "lab_times",
               "mean_over")
    names = {name: getattr(data, name) for name in readers}
    names.update(number=number, g=lambda value: f"{value:g}", sum=sum, len=len, min=min, max=max, float=float,
                 round=round)

    def fill(match):
        value = str(eval(match.group(1), {"__builtins__": {}, **names}))  # our own sources, no user input
        return re.sub(r"^-(?=\d)", "−", value)  # a negative number, with the pages' minus sign

    return FIELD.sub(fill, source)


# a number a sentence may hold as text: the paper's constants and the project's settings, not measurements
CONSTANTS = {
    "1806.01267": "the paper's arXiv number",
    "3.11": "a Python version", "3.13": "a Python version", "2.13.0": "torch's version",
    "0.1": "the Reacher's first link (the paper)", "0.11": "its second link",
    "90 minutes": "the lab handout's length: its plan, not a measurement",
    "7.6": "10 tanh(1), arithmetic", "0.02": "Flappy Bird's sigma, a setting (--sigma)",
    "0.05": "the Reacher's control law, theta-dot = 0.05 a (the paper)",
    "0.5": "a setting (gamma) or one half",
    "0.99": "DDPG's gamma, the paper's", "0.01": "the Reacher's action cost w, a setting",
    "0.005": "the Mover's sigma_1 in the paper", "0.002": "its sigma_2",
    "0.9": "a setting (gamma, a quantile) or the Mover's goal, nine demonstrator episodes in ten",
    "0.97": "a setting (gamma) the Mover tries beside its default",
    "0.95": "the AUC a gradient-penalty weight must keep (benchmarks/gaifo_penalty.py's rule)",
    "0.0001": "Flappy Bird's last epsilon (Keras-FlappyBird's)",
}
MEASURED = re.compile(r"(?<![\w.])(?:\d+\.\d+|\d+(?:\.\d+)? ?(?:%|min\b|minutes\b|s\b|h\b|hours\b))")


def typed_numbers(source):
    """The measured-looking numbers (decimals, percentages, times, intervals) typed into a source's
    sentences: outside fields, code, links' targets and CONSTANTS. A test requires none."""
    text = FIELD.sub(" ", source)
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"`[^`]*`", " ", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    allowed = {"95 %", "90 %"}  # the intervals' and the goal's levels, constants of the analysis
    return [m.group(0) for m in MEASURED.finditer(text)
            if m.group(0) not in CONSTANTS and m.group(0) not in allowed]


# words that rank, order or qualify results: outside a field, only in these phrases, each a statement of the
# paper, of the method or of a setting (its reason), never of what a run measured
COMPARING = re.compile(r"\b(?:best|worst|second|beats?|beaten|wins?|faster|slower|sooner|soonest|worse|better|"
                       r"the only|every seed|in every|every task|both seeds|seeds? of (?:two|three)|most evaluations|not past|"
                       r"highest|lowest|ahead|behind|outperforms?|never|"
                       r"from (?:its|the|step|\d)[^.,:;|]{0,30}? on)\b", flags=re.I)
PHRASES = {
    # the paper's claims, quoted as the claims the pages judge
    "the internal-model reward beats the sparse reward": "the paper's Reacher claim",
    "the internal-model reward beats sparse, nearly reaches dense, and beats PM and GM": "the same, in full",
    "the internal-model reward beats sparse*": "the claim, as a judged item's title",
    "predicting the next position is best": "the paper's Mover claim",
    "Predicting only the next position is best": "the same, as a judged item's title",
    "converges faster than the game reward and beats behaviour cloning": "the paper's Flappy Bird claim",
    "converges faster than the game reward, whose reward is delayed, and beats behaviour cloning":
        "the same, in full",
    "The proposed reward converges faster than the game reward": "the same, as a judged item's title",
    "It beats behaviour cloning on the same": "the same, as a judged item's title",
    "learns faster than curiosity and Δscore": "the paper's Mario claim",
    "It is faster than Δposition early on": "the paper's Mario claim, its second part",
    # the scores' directions and the methods' definitions
    "lower is better": "the Reacher's score is a distance",
    "never flapping": "a policy: the bird that never flaps", "never flap": "the same",
    "never actions": "what the demonstrations hold (the paper's setting)",
    "seeds never used in training": "the evaluation's seeds, a setting", "training never sees": "the same",
    "look-ahead": "the Flappy expert's name", "steps a second": "a unit",
    "a second model": "theta_0, the contrast's definition", "a second virtual environment": "a setting up",
    "the second reuses": "the lab's second command", "second command": "the same", "beats a run of": "the probability of improvement's definition",
    "X beats Y": "the same", "can beat another": "the same",
    "better than ζ": "the hinge's definition", "explains a transition better than θ₀": "the contrast's definition",
    "explains better than": "the same", "predicts the next position better than θ": "the same",
    "leads to": "DAC's absorbing state",
    "never stops the next command": "an engineering rule", "never change": "the refused demonstrations' definition",
    "a run never stopped": "resume's definition", "never saturates": "the linear psi's property",
    "it never saw": "held-out's definition", "never saw a transition": "the critic's lack of data, by construction",
    "in every summary": "what the summaries print", "in every script": "the one definition of the contrast",
    "better or worse than tanh": "a lab question", "better at every level": "a performance profile's reading",
    "faster kernels": "--fast's definition", "a better-fitted θ": "a question to try",
    "do better": "a definition's aim", "the lowest row where pipes move": "an image-processing rule",
    "behind the target": "a place in the arena",
    "where θ₀ predicts better": "the contrast's sign, its definition",
    "(every task and seed together)": "the IQM's definition",
    "where its wins are small and its losses large": "the probability of improvement's reading",
    "Where is the proposed reward highest": "a lab question",
    # a question whose answer the field right after it writes from the runs
    "best state-only method |": "the column's cells", "ahead of both": "ahead_from's answer follows",
    "ahead of next state:": "holds' answer follows", "ahead of sparse:": "the same", "ahead of BC at the end:": "the same",
    "is ahead of BC's": "ahead_from's answer follows",
}


def typed_comparisons(source):
    """The comparing words (COMPARING) typed into a source's sentences outside fields, code and PHRASES. A test
    requires none: a ranking of results is written by a field from the run files."""
    text = FIELD.sub(" ", source)
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"`[^`]*`", " ", text)
    text = re.sub(r"\s+", " ", text)  # a phrase broken over lines, or in a list item, is the same phrase
    for phrase in PHRASES:
        text = text.replace(phrase, " ")
    return [text[max(0, m.start() - 40):m.end() + 20].replace("\n", " ") for m in COMPARING.finditer(text)]


def main(argv=None):
    parser = argparse.ArgumentParser(description="Make the student pages from docs/source/ and the run files")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 where a page differs")
    options = parser.parse_args(argv)
    stale = []
    for name, page in PAGES.items():
        made = build((SOURCES / name).read_text())
        if options.check:
            if not page.exists() or page.read_text() != made:
                stale.append(str(page.relative_to(ROOT)))
        elif not page.exists() or page.read_text() != made:
            page.write_text(made)
            print(f"wrote {page.relative_to(ROOT)}")
    if stale:
        raise SystemExit(f"not what the docs build makes: {', '.join(stale)} (python docs/build.py writes "
                         "them)")


if __name__ == "__main__":
    main()
