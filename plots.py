"""The figure and summary of a run folder: each curve's finished runs read back, their mean and 95 %
t-interval across seeds, figure.png and summary.md, and the table of the state-only methods against the
hand-crafted reward. The scripts call it at their end; docs/overview.py reads runs through it; on its own it
redraws a folder's figure from its metrics.csv files:

    python plots.py runs/reacher_smoke --lower-is-better
"""

import argparse
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np

import common


def read_metrics(path):
    """{column: values} of a metrics.csv (common.read_csv; metrics_problem says whether it can be used)."""
    header, *rows = common.read_csv(path) or [[]]
    return {k: np.array([float(r[i]) for r in rows]) for i, k in enumerate(header)} if rows else {}


def whole_row(row, header):
    """Whether a csv row is whole: one number per column (a kill may leave a last row half written)."""
    try:
        return len(row) == len(header) and all(isinstance(float(v), float) for v in row)
    except ValueError:
        return False


def metrics_problem(path, config):
    """Why a finished run's metrics.csv cannot stand for the run (None where it can): it does not read as
    numbers under one header, has no row, or does not end at the run's last evaluation, step
    total_timesteps of its config (behaviour cloning's one row: step 0)."""
    try:
        header, *rows = common.read_csv(path) or [[]]
    except (OSError, common.DamagedFile) as err:
        return f"cannot be read ({err})"
    if header[:2] != ["step", "score"]:
        return "has no header of step and score"
    if not rows:
        return "has no row"
    if not all(whole_row(r, header) for r in rows):
        return "holds a row that is not one number a column"
    steps = [float(r[0]) for r in rows]
    total = config.get("total_timesteps")
    want = 0 if config.get("reward") == "bc" else total
    if want is not None and steps[-1] != want:
        return f"ends at step {steps[-1]:g}, not at the last evaluation ({want})"
    every = config.get("eval_every")
    if every and total and config.get("reward") != "bc":  # every eval_every steps and the last, from 0 or not
        grid = sorted(set(range(every, total, every)) | {total})
        if steps not in (grid, [0, *grid]):
            return "does not hold each evaluation step once (a row missing or repeated)"
    return None


def gather_runs(exp_dir, names, wanted=None, column="score"):
    """{name: (steps, [score per seed])} for every finished run under exp_dir/<name>/seed*/; with
    `wanted` (runs.settings(), or a curve's name -> its settings), only the runs made with those settings:
    the others are named and left out, as is a run whose config.json or metrics.csv does not read, or does
    not hold each of its evaluations once. A seed's score is its own row at each evaluation step: a seed
    whose steps are not its curve's others' (the most common, then the longest) is named and left out,
    never cut to the others' length."""
    out = {}
    for name in names:
        curves = []
        for path in sorted(Path(exp_dir, name).glob("seed*/metrics.csv")):
            try:
                config = common.read_json(path.with_name("config.json"))
            except (OSError, common.DamagedFile) as err:
                if wanted is None and not path.with_name("config.json").exists():
                    config = {}
                else:
                    print(f"{err}: left out (the same command without --plot-only runs it again)")
                    continue
            want = wanted(name) if callable(wanted) else wanted or {}
            differ = [k for k, v in want.items() if json.dumps(config.get(k)) != json.dumps(v)]
            problem = metrics_problem(path, config)
            if differ:
                print(f"{path.parent}: made with other settings ({', '.join(sorted(differ))}), not plotted")
            elif problem:
                print(f"{path.parent}: its metrics.csv {problem}, left out (the same command without "
                      "--plot-only runs it again)")
            else:
                curves.append((path.parent, read_metrics(path)))
        if curves:
            counts = Counter(tuple(c["step"]) for _, c in curves)
            steps = max(counts, key=lambda k: (counts[k], len(k)))
            for folder, c in curves:
                if tuple(c["step"]) != steps:
                    print(f"{folder}: its evaluation steps are not those of the curve's other seeds, left "
                          "out")
            kept = [c[column] for _, c in curves if tuple(c["step"]) == steps]
            out[name] = (np.array(steps), np.stack(kept))
    return out


def mean_ci(values, axis=0):
    """Mean and half-width of the 95 % t-interval across seeds (0 for a single seed)."""
    values = np.asarray(values, dtype=float)
    n = values.shape[axis]
    mean = values.mean(axis=axis)
    if n < 2:
        return mean, np.zeros_like(mean)
    import scipy.stats  # (0.9 s to import: only where an interval is drawn)

    return mean, scipy.stats.t.ppf(0.975, n - 1) * values.std(axis=axis, ddof=1) / math.sqrt(n)


def state_only_table(runs, labels, reference, methods, start, lower_is_better, fraction=0.9):
    """Markdown: each state-only method's final score and the first evaluation step at which it gets
    `fraction` of the way from `start` (doing nothing's score) to the `reference` curve's final mean
    score (the hand-crafted reward's), each seed's and their mean +- 95 % CI where every seed gets there."""
    steps, scores = runs[reference]
    goal = start + fraction * (scores[:, -1].mean() - start)
    rows = [f"Goal: {goal:.4g}, {fraction * 100:.0f} % of the way from doing nothing ({start:.4g}) to the "
            f"final mean score of {labels.get(reference, reference)} ({scores[:, -1].mean():.4g}).", "",
            "| state-only method | final score (mean ± 95 % CI) | first step at the goal, per seed | "
            "mean ± 95 % CI |", "|---|---|---|---|"]
    for name in [m for m in methods if m in runs]:
        steps, scores = runs[name]
        reached = scores <= goal if lower_is_better else scores >= goal
        first = [int(steps[row.argmax()]) if row.any() else None for row in reached]
        mean, ci = mean_ci(scores[:, -1])
        final = f"{mean:.4f} ± {ci:.4f}" if len(scores) > 1 else f"{mean:.4f}"
        if None in first:
            at_goal = f"{len(first) - first.count(None)} of {len(first)} seeds get there"
        elif len(first) == 1:
            at_goal = "—"  # one seed has no interval
        else:
            step_mean, step_ci = mean_ci(first)
            at_goal = f"{step_mean:.0f} ± {step_ci:.0f}"
        per_seed = ", ".join("never" if f is None else str(f) for f in first)
        rows.append(f"| {labels.get(name, name)} | {final} | {per_seed} | {at_goal} |")
    return "\n".join(rows)


def readable(value):
    """A level as a reader reads it: 4 significant digits, and 0 for what only rounding keeps from 0."""
    return "0" if abs(value) < 1e-9 else f"{value:.4g}"


def levels_near(levels, shown):
    """The levels near the curves (drawn to scale), and the notes of those far outside them (named in the
    legend, off the data: 'expert: 1000, above the axes')."""
    low, high = min(shown), max(shown)
    span = max(high - low, 1e-9)
    near = {k: v for k, v in levels.items() if low - 0.5 * span <= v <= high + 0.5 * span}
    far = [f"{k}: {readable(v)}, {'above' if v > high else 'below'} the axes" for k, v in levels.items()
           if k not in near]
    return near, far


def plot_and_summarise(exp_dir, runs, labels, levels, ylabel, title, lower_is_better, note="",
                       bounds=(-np.inf, np.inf), compare=None, xlabel="environment steps"):
    """figure.png: mean learning curve per reward with, from 4 seeds, its 95 % band (with 2 or 3, each
    seed's curve thinly instead: their bands would hide each other), dotted levels; summary.md: final
    score per curve, mean +- CI and each seed's. The bands are clipped to the score's `bounds`.
    compare: (reference curve, state-only curves, doing nothing's score) for summary.md's
    state_only_table, where the reference curve was run; the figure then has two panels on one scale, the
    paper's curves and the state-only methods beside the reference curve. The legend sits below the
    panels, with the levels too far from the curves to draw to scale."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp_dir = Path(exp_dir)
    palette = [f"C{k}" for k in range(10) if k != 7] + ["black"]  # C7 is gray, the levels' colour
    colors = {name: palette[k % len(palette)] for k, name in enumerate(runs)}
    panels = [(title, list(runs))]
    if compare and compare[0] in runs and any(m in runs for m in compare[1]):
        reference, methods = compare[0], [m for m in compare[1] if m in runs]
        paper = [name for name in runs if name not in methods or name.startswith("proposed")]
        peers = [reference, *[m for m in methods if m != reference]]
        peers_title = "state-only methods, " + labels.get(reference, reference)
        panels = [("the paper's curves", paper), (peers_title, peers)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.6), squeeze=False)
    rows = ["| curve | final score (mean ± 95 % CI) | seeds | per seed |", "|---|---|---|---|"]
    for name, (steps, scores) in runs.items():
        mean, ci = mean_ci(scores)
        per_seed = ", ".join(f"{s:.4g}" for s in scores[:, -1])
        interval = f"{ci[-1]:.4f}" if len(scores) > 1 else "—"  # one seed has no interval
        label = labels.get(name, name)
        rows.append(f"| {label} | {mean[-1]:.4f} ± {interval} | {scores.shape[0]} | {per_seed} |")
    handles = {}
    shown = [v for _, scores in runs.values() for v in (scores.min(), scores.max())]
    near, far = levels_near(levels, shown)  # one scale for every panel
    low, high = min(shown + list(near.values())), max(shown + list(near.values()))
    for ax, (panel_title, names) in zip(axes[0], panels):
        for name in names:
            steps, scores = runs[name]
            mean, ci = mean_ci(scores)
            color = colors[name]
            if len(steps) == 1:  # a level (no learning curve): behaviour cloning
                handles[name] = ax.axhline(mean[0], ls="--", lw=1.5, color=color)
                if ci[0] > 0:
                    ax.axhspan(mean[0] - ci[0], mean[0] + ci[0], color=color, alpha=0.08)
            else:
                (handles[name],) = ax.plot(steps, mean, lw=1.8, color=color)
                if len(scores) >= 4:
                    ax.fill_between(steps, np.maximum(mean - ci, bounds[0]), np.minimum(mean + ci, bounds[1]),
                                    color=color, alpha=0.15 if len(names) <= 4 else 0.07, lw=0)
                elif len(scores) > 1:  # 2 or 3 seeds: each one's curve, thinly (bands would hide each other)
                    for seed_scores in scores:
                        ax.plot(steps, seed_scores, lw=0.7, alpha=0.5, color=color)
        for label, value in near.items():
            ax.axhline(value, color="gray", ls=":", lw=1)
            ax.annotate(label, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8, color="gray",
                        ha="left", va="bottom")
        pad = 0.06 * max(high - low, 1e-9)
        ax.set_ylim(low - pad, high + pad)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel + (" (lower is better)" if lower_is_better else " (higher is better)"))
        ax.set_title(panel_title if len(panels) > 1 else title, fontsize=10)
        ax.grid(alpha=0.3)
    if len(panels) > 1:
        fig.suptitle(title)
    notes = [plt.Line2D([], [], ls="none") for _ in far]  # the far levels: text in the legend
    entries = len(runs) + len(far)
    fig.legend([handles[name] for name in runs] + notes, [labels.get(name, name) for name in runs] + far,
               fontsize=8, loc="lower center", ncol=min(entries, 3), frameon=False)
    fig.tight_layout(rect=(0, 0.045 * ((entries + 2) // 3), 1, 1))
    common.atomic_write(exp_dir / "figure.png", lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    levels_md = "".join(f"\n- {k}: {v:.4f}" for k, v in levels.items())
    text = f"# {title}\n\n{note}\n\n" + "\n".join(rows)
    text += ("\n\nReference levels:" + levels_md if levels else "") + "\n"
    if compare and compare[0] in runs:
        reference, methods, start = compare
        text += ("\n## The state-only methods against the hand-crafted reward\n\n"
                 + state_only_table(runs, labels, reference, methods, start, lower_is_better) + "\n")
    common.atomic_write(exp_dir / "summary.md", lambda tmp: Path(tmp).write_text(text))
    return text


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="figure.png and summary.md of a run folder's finished runs "
                                     "(its curves: the folders that hold seed*/metrics.csv)")
    parser.add_argument("exp_dir", type=Path, help="an experiment folder, e.g. runs/reacher")
    parser.add_argument("--lower-is-better", action="store_true", help="the score is a distance or a cost")
    parser.add_argument("--ylabel", default="score")
    opts = parser.parse_args()
    curves = sorted(p.name for p in opts.exp_dir.iterdir() if any(p.glob("seed*/metrics.csv")))
    finished = gather_runs(opts.exp_dir, curves)
    if not finished:
        raise SystemExit(f"error: no finished runs under {opts.exp_dir}")
    print(plot_and_summarise(opts.exp_dir, finished, {}, {}, opts.ylabel, opts.exp_dir.name,
                             opts.lower_is_better))
