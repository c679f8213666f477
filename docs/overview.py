"""One verdict across the four tasks, as the field reports few-seed results (rliable, Agarwal et al. 2021).

    python docs/overview.py [--runs docs/runs] [--out docs]

Reads the committed runs of the four experiments (docs/runs/<experiment>/<curve>/seed<k>/metrics.csv and
each summary.md's reference levels) and writes overview.png and overview.md: each method's final score
normalised per task (doing nothing = 0, the expert = 1), the interquartile mean (IQM) across tasks and runs
with a 95 % stratified-bootstrap interval, the probability that each method beats the paper's reward, and a
performance profile. Only the methods that every task has are aggregated (the Mover's hand-crafted reward
is its designer's, paid at the target); the others (PM, GM, BC, the next-position model, the Mover's dense (9),
curiosity, Δscore) are in the per-task table only. The bootstrap's seed is fixed: the
same runs give the same bytes.
"""

import argparse
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import common  # noqa: E402
import plots  # noqa: E402

# each task: its figure's hand-crafted reward, the paper's internal-model curve, and the names of its levels
TASKS = {
    "reacher": dict(title="Reacher", hand_crafted="dense", proposed="proposed", expert="expert"),
    "mover": dict(title="Mover", hand_crafted="dense_bonus", proposed="proposed", expert="demonstrator"),
    "flappy": dict(title="Flappy Bird", hand_crafted="game", proposed="proposed", expert="expert"),
    "mario": dict(title="Super Mario Bros.", hand_crafted="position", proposed="proposed",
                  expert="expert videos (mean x)"),
}
METHODS = {"hand-crafted": "the task's hand-crafted reward (dense; dense with an arrival bonus; game; Δposition)",
           "proposed": "proposed: the paper's internal-model reward", "contrast": "contrast (ours)",
           "gaifo": "GAIfO", "bco": "BCO"}
SHORT = {"hand-crafted": "hand-crafted", "proposed": "proposed (paper)", "contrast": "contrast (ours)",
         "gaifo": "GAIfO", "bco": "BCO"}  # the figure's labels
WORDS = {"hand-crafted": "the hand-crafted rewards", "proposed": "the paper's reward",
         "contrast": "the contrast (ours)", "gaifo": "GAIfO", "bco": "BCO"}  # in a sentence
BASELINE = "proposed"  # the probability of improvement is of each method over this one
SEEDS = (1, 2)  # the seeds every task has (Mario was run with two): the aggregate's runs
REPS = 2000  # bootstrap replications of the IQM; of the probability of improvement and the profile, a fifth


def levels(summary, expert):
    """(doing nothing, the expert's level) from a figure's summary.md: its state-only table's "from doing
    nothing (x)" and its reference levels; one line (exit 1) where the file does not hold them."""
    try:
        text = common.read_text(summary)
    except (OSError, common.DamagedFile) as err:  # missing, a folder, or bytes that are not text
        raise SystemExit(f"error: {summary} does not read ({type(err).__name__}): the script's command "
                         "without --plot-only writes it again") from None
    value = r"(-?\d+(?:\.\d+)?)"  # a number as the scripts write it: "0.0.0" or "0..197" is none
    nothing = re.search(rf"from doing nothing \({value}\)", text)
    found = dict(re.findall(rf"^- (.+): {value}$", text, flags=re.M))
    if nothing is None or expert not in found:
        what = "doing nothing's score" if nothing is None else f"the level '{expert}'"
        raise SystemExit(f"error: {summary} holds no {what}: the script's command without --plot-only writes "
                         "it again")
    return float(nothing.group(1)), float(found[expert])


def final_scores(exp_dir, curve, seeds):
    """{seed: the final score} of a curve's finished runs, each its row at its last evaluation; a run whose
    config.json or metrics.csv does not read, or does not hold each of its evaluations once, is named in a
    line and left out (plots.metrics_problem, as the scripts' figures read them)."""
    out = {}
    for seed in seeds:
        path = Path(exp_dir) / curve / f"seed{seed}" / "metrics.csv"
        if not path.exists():
            continue
        config_file = path.with_name("config.json")
        try:  # without one (a made-up run), its steps are not checked
            config = common.read_json(config_file) if config_file.exists() else {}
        except (OSError, common.DamagedFile) as err:
            print(f"{path.parent}: its config.json does not read ({type(err).__name__}), left out")
            continue
        problem = plots.metrics_problem(path, config)
        if problem:
            print(f"{path.parent}: its metrics.csv {problem}, left out")
            continue
        out[seed] = float(plots.read_metrics(path)["score"][-1])
    return out


def normalised(runs_dir, tasks=TASKS, methods=METHODS, seeds=SEEDS):
    """{method: array (runs, tasks)} of normalised final scores, (s - nothing) / (expert - nothing), a run
    per seed; and {task: {curve: {seed: normalised score}}} of every curve and seed (the per-task table)."""
    matrix = {m: np.zeros((len(seeds), len(tasks))) for m in methods}
    per_task = {}
    for j, (task, spec) in enumerate(tasks.items()):
        exp = Path(runs_dir) / task
        nothing, expert = levels(exp / "summary.md", spec["expert"])
        curves = sorted(p.parent.parent.name for p in exp.glob("*/seed*/metrics.csv"))
        per_task[task] = {}
        for curve in dict.fromkeys(curves):
            scores = final_scores(exp, curve, range(1, 10))
            per_task[task][curve] = {k: (v - nothing) / (expert - nothing) for k, v in scores.items()}
        for m in methods:
            curve = spec["hand_crafted"] if m == "hand-crafted" else spec.get(m, m)
            values = per_task[task].get(curve, {})
            missing = [k for k in seeds if k not in values]
            if missing:
                raise SystemExit(f"error: {exp / curve}: no finished run of seed {missing[0]}")
            matrix[m][:, j] = [values[k] for k in seeds]
    return matrix, per_task


def verdict(matrix, baseline=BASELINE, reps=REPS, seed=0):
    """rliable's aggregate of each method (IQM with its 95 % interval), its probability of improvement over
    `baseline` (with its interval), and its performance profile (the fraction of runs above each tau)."""
    import warnings

    from rliable import library as rly
    from rliable import metrics

    def iqm(scores):
        return np.array([metrics.aggregate_iqm(scores)])

    def improvement(x, y):
        return np.array([metrics.probability_of_improvement(x, y)])

    pairs = {m: (matrix[m], matrix[baseline]) for m in matrix if m != baseline}
    taus = np.linspace(-0.1, 1.1, 61)
    with warnings.catch_warnings():  # arch's notice that rliable's random_state= is an older keyword
        warnings.simplefilter("ignore", FutureWarning)
        point, interval = rly.get_interval_estimates(matrix, iqm, reps=reps,
                                                     random_state=np.random.RandomState(seed))
        np.random.seed(seed)  # rliable's bootstrap of two independent sets draws from numpy's own generator
        poi, poi_interval = rly.get_interval_estimates(pairs, improvement, reps=reps // 5,
                                                       random_state=np.random.RandomState(seed))
        np.random.seed(seed)  # the profile's bootstrap draws from numpy's global generator
        profiles, profile_cis = rly.create_performance_profile(matrix, taus, reps=reps // 5)
    return dict(iqm={m: float(point[m][0]) for m in matrix},
                iqm_ci={m: interval[m][:, 0].tolist() for m in matrix},
                poi={m: float(poi[m][0]) for m in pairs},
                poi_ci={m: poi_interval[m][:, 0].tolist() for m in pairs},
                taus=taus, profiles=profiles, profile_cis=profile_cis)


def plot(path, result, methods=METHODS, baseline=BASELINE):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(14, 4.2))
    names = list(methods)
    colors = {m: f"C{k}" for k, m in enumerate(names)}
    for k, m in enumerate(names):
        low, high = result["iqm_ci"][m]
        a.plot([low, high], [k, k], color=colors[m], lw=6, alpha=0.5, solid_capstyle="butt")
        a.plot(result["iqm"][m], k, "o", color=colors[m])
    a.set_yticks(range(len(names)), [SHORT.get(m, m) for m in names], fontsize=9)
    a.set_xlabel("IQM of the normalised final score\n(0: doing nothing, 1: the expert)")
    a.set_title("interquartile mean, 95 % interval", fontsize=10)
    others = [m for m in names if m in result["poi"]]
    for k, m in enumerate(others):
        low, high = result["poi_ci"][m]
        b.plot([low, high], [k, k], color=colors[m], lw=6, alpha=0.5, solid_capstyle="butt")
        b.plot(result["poi"][m], k, "o", color=colors[m])
    b.axvline(0.5, color="gray", ls=":", lw=1)
    b.set_yticks(range(len(others)), [SHORT.get(m, m) for m in others], fontsize=9)
    b.set_xlim(-0.02, 1.02)
    b.set_xlabel(f"P(method > {baseline}), 0.5: neither")
    b.set_title("probability of improvement over the paper's reward", fontsize=10)
    for m in names:
        c.plot(result["taus"], result["profiles"][m], color=colors[m], label=SHORT.get(m, m))
        c.fill_between(result["taus"], *result["profile_cis"][m], color=colors[m], alpha=0.15, lw=0)
    c.set_xlabel("normalised score τ")
    c.set_ylabel("fraction of runs above τ")
    c.set_title("performance profile", fontsize=10)
    c.legend(fontsize=8, loc="upper right")
    for ax in (a, b, c):
        ax.grid(alpha=0.3)
    fig.suptitle(f"Across the four tasks: seeds {', '.join(map(str, SEEDS))} of each (rliable)")
    fig.tight_layout()
    common.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def in_words(result, names=WORDS, baseline=BASELINE):
    """The verdict of the three panels in one paragraph, with its uncertainty: the two methods of the highest
    IQM, whether their intervals overlap, how often the leader's runs beat the baseline's, whether their
    profiles cross; the last method, and on which panels it is last; and a method whose probability of
    improvement and IQM disagree, with why they can."""
    iqm, ci, poi, poi_ci, profiles = (result[k] for k in ("iqm", "iqm_ci", "poi", "poi_ci", "profiles"))
    order = sorted(iqm, key=iqm.get, reverse=True)
    first, second, last = order[0], order[1], order[-1]
    overlap = ci[first][0] <= ci[second][1]
    text = (f"**The verdict.** {names[first][0].upper() + names[first][1:]} and {names[second]} lead, with IQMs of {iqm[first]:.3f} and "
            f"{iqm[second]:.3f} whose intervals {'overlap' if overlap else 'do not overlap'}")
    leader = first if first != baseline else second
    low, high = poi_ci[leader]
    text += (f"; a run of {names[leader]} beats a run of {names[baseline]} on the same task with probability "
             f"{poi[leader]:.2f} ({low:.2f} to {high:.2f}"
             f"{', an interval that holds 0.5' if low <= 0.5 <= high else ''})")
    gap = profiles[first] - profiles[second]
    crossing = (gap > 1e-9).any() and (gap < -1e-9).any()
    text += f", and their performance profiles {'cross' if crossing else 'do not cross'}: "
    text += "neither is clearly the better. " if overlap or crossing or low <= 0.5 <= high else \
        f"{names[first]} is the better. "
    panels = ["IQM"]
    if last in poi and all(poi[last] <= poi[m] for m in poi):
        panels.append("probability of improvement")
    if all((profiles[last] <= profiles[m] + 1e-9).all() for m in profiles):
        panels.append("profile")
    text += (f"{names[last][0].upper() + names[last][1:]} is last ({iqm[last]:.3f}) on " +
             ("every panel" if len(panels) == 3 else "the " + " and the ".join(panels)) + ".")
    often = [m for m in order if m in poi and poi[m] > 0.5 and iqm[m] < iqm[baseline]]
    if often:  # beats the baseline more often than not, by less
        text += (" The probability of improvement counts how often a run beats the other, not by how much: "
                 + "; ".join(f"a run of {names[m]} beats one of {names[baseline]} more often than not "
                             f"({poi[m]:.2f}), with the lower IQM ({iqm[m]:.3f} against {iqm[baseline]:.3f})"
                             for m in often) + ": winning by little and losing by much.")
    return text


def report(result, per_task, methods=METHODS, tasks=TASKS):
    lines = [
        "# Across the four tasks: which state-only method is best?",
        "",
        "Made by `python docs/overview.py` from the committed runs under docs/runs/ (rliable: Agarwal et "
        "al. 2021, *Deep Reinforcement Learning at the Edge of the Statistical Precipice*). Each run's final "
        "score is normalised per task, (score − doing nothing) / (expert − doing nothing), with the "
        "levels of the task's summary.md: the Reacher's distance of doing nothing and the analytic "
        "expert's, the Mover's success rate of doing nothing (0) and the demonstrator's, Flappy Bird's "
        "steps of never flapping and the expert's, Mario's start (x = 40) and the expert videos' mean x. "
        "The aggregate takes seeds "
        f"{', '.join(map(str, SEEDS))} of every task (Mario was run with two), so {len(SEEDS) * len(tasks)} "
        f"runs a method; intervals are 95 % stratified-bootstrap intervals ({REPS} replications, seed 0; "
        f"{REPS // 5} for the probability of improvement and the profile).",
        "",
        "With two runs a task the bootstrap resamples between two values, so these intervals show the spread "
        "of these runs, narrower than what another pair of seeds could give: a difference inside a few "
        "hundredths is no finding.",
        "",
        "![IQM, probability of improvement and performance profile](overview.png)",
        "",
        in_words(result),
        "",
        "| method | IQM of the normalised final score (95 % interval) | P(method > proposed) (95 % "
        "interval) |",
        "|---|---|---|",
    ]
    for m, label in methods.items():
        low, high = result["iqm_ci"][m]
        poi = "—"
        if m in result["poi"]:
            p_low, p_high = result["poi_ci"][m]
            poi = f"{result['poi'][m]:.2f} ({p_low:.2f} to {p_high:.2f})"
        lines.append(f"| {label} | {result['iqm'][m]:.3f} ({low:.3f} to {high:.3f}) | {poi} |")
    lines += ["", "Every curve of every task, normalised final score per seed (the aggregate reads only the "
              "methods above; PM, GM, BC, the next-position model, the Mover's dense (9), curiosity and Δscore "
              "are here only):", ""]
    for task, curves in per_task.items():
        lines.append(f"- {tasks[task]['title']}: " + "; ".join(
            f"{curve} " + ", ".join(f"{v:.3f}" for _, v in sorted(values.items()))
            for curve, values in curves.items()))
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default=str(ROOT / "docs" / "runs"), help="the experiments' folder")
    parser.add_argument("--out", default=str(ROOT / "docs"), help="where overview.png and overview.md go")
    opts = parser.parse_args()
    matrix, per_task = normalised(opts.runs)
    result = verdict(matrix)
    out = Path(opts.out)
    plot(out / "overview.png", result)
    text = report(result, per_task)
    common.atomic_write(out / "overview.md", lambda tmp: Path(tmp).write_text(text))
    print(text)


if __name__ == "__main__":
    main()
