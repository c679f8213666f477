"""How each script reads: its length, its longest line, and how much of its training loop is the algorithm.

    python benchmarks/code_shape.py [FOLDER]   # FOLDER: another checkout (default: this one)

A line of a run function (train_run; Mario's train_run, a3c_worker and a3c_evaluator) is *plumbing* when
its statement only serves the run's files: the metrics rows and their statistics, checkpoints and resume, the
GIF, the progress bar, and the error and stop handling of processes. The rest (the networks, the environment,
acting, the replay memory, the updates, the evaluation call) is the *algorithm*. Counted in non-blank,
non-comment lines of the function's body, the docstring left out; a compound statement (if, for, with,
try) whose body is all plumbing is plumbing, its first line included.
"""

import ast
import io
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ["reacher.py", "mover.py", "flappy.py", "mario.py"]
RUN_FUNCTIONS = {"reacher.py": ["train_run"], "mover.py": ["train_run"], "flappy.py": ["train_run"],
                 "mario.py": ["train_run", "a3c_worker", "a3c_evaluator"]}
# names whose use makes a statement plumbing
PLUMBING = {
    "stats", "checkpoint", "log", "METRICS", "columns", "log_once", "LoopStats", "Checkpointer", "MetricsLog",
    "RunLog", "Evaluations", "evaluations",
    "save_gif", "gif", "report_progress", "bar",  # what a row logs, the GIF, the progress bar
    "train_return", "reward_sum", "updates", "losses", "sums", "means", "sps", "seconds", "start", "time",
    "now", "last_step", "last_time", "snapshot",  # the interval's statistics, kept by hand
    "nets", "rngs", "load_checkpoint", "save_checkpoint", "reset_rng", "checkpoint_due",
    "resumed", "first_step", "saved", "out", "resume_shared", "wait_for",  # checkpoints and resume
    "errors", "traceback", "init_worker", "SIGINT", "SIG_IGN", "run_processes", "in_child",  # processes
}


def code_lines(source, first, last):
    """The line numbers from first to last that hold code (not blank, not only a comment)."""
    lines = set()
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    for tok in tokens:
        if tok.type not in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
                            tokenize.ENDMARKER) and tok.start[0] <= last and tok.end[0] >= first:
            lines.update(range(max(tok.start[0], first), min(tok.end[0], last) + 1))
    return lines


def is_plumbing(node):
    """A statement that names a plumbing variable, or calls the run library's plumbing (runs.save_checkpoint)."""
    names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
    names |= {n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
              and n.value.id in ("runs", "signal")}
    return bool(names & PLUMBING)


def count(source, node):
    """(algorithm lines, plumbing lines) of a statement list, recursively."""
    algorithm = plumbing = 0
    for stmt in node:
        body = [b for field in ("body", "orelse", "finalbody") for b in getattr(stmt, field, [])]
        body += [b for h in getattr(stmt, "handlers", []) for b in h.body]
        if body and not isinstance(stmt, ast.FunctionDef):
            header = code_lines(source, stmt.lineno, stmt.body[0].lineno - 1)
            a, p = count(source, body)
            if a == 0:  # the whole compound statement serves the files
                plumbing += p + len(header)
            else:
                algorithm += a + (len(header) if not is_plumbing_header(stmt) else 0)
                plumbing += p + (len(header) if is_plumbing_header(stmt) else 0)
            continue
        n = len(code_lines(source, stmt.lineno, stmt.end_lineno))
        if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant):
            continue  # a docstring
        if is_plumbing(stmt):
            plumbing += n
        else:
            algorithm += n
    return algorithm, plumbing


def is_plumbing_header(stmt):
    return isinstance(stmt, ast.Try)  # try/except around a process's work: error handling


def main(root=ROOT):
    print("| script | lines | longest line | run function | lines (body) | algorithm | share |")
    print("|---|---|---|---|---|---|---|")
    for script in SCRIPTS:
        source = (Path(root) / script).read_text()
        lines = source.splitlines()
        tree = ast.parse(source)
        functions = {f.name: f for f in tree.body if isinstance(f, ast.FunctionDef)}
        for name in RUN_FUNCTIONS[script]:
            a, p = count(source, functions[name].body)
            print(f"| {script} | {len(lines)} | {max(map(len, lines))} | {name} | {a + p} | {a} | "
                  f"{a / (a + p):.0%} |")


if __name__ == "__main__":
    main(*sys.argv[1:])
