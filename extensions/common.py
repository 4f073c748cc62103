"""common.py -- what every study shares: its report's rows, one number each with its interval over seeds (`stat`),
and `write_report`, which writes them as study_NAME.csv and as tables in study_NAME.md: no sentences."""
import csv
import io
import os

import numpy as np

import ppo
import run_all
from run_all import jsonable, paired_permutation_test, run_id, sweep_world, t_interval, write_text

ROW_COLS = ("kind", "model", "setting", "variant", "what", "n_seeds", "mean", "ci_lo", "ci_hi", "p")


def validation_seeds(n):
    """The first n validation runs' seeds: every choice is made on these, never on test runs."""
    return list(range(ppo.VALIDATION_SEED, ppo.VALIDATION_SEED + n))


def specs(configs):
    return [{"id": run_id(c), "config": jsonable(c)} for c in configs]


def groups(results, key):
    """{key(config): [results sorted by seed]}"""
    out = {}
    for r in results:
        out.setdefault(key(r["config"]), []).append(r)
    return {k: sorted(v, key=lambda r: r["config"]["seed"]) for k, v in out.items()}


def returns(group, like=None):
    """Each run's mean return in the group's (seed) order, or on the seeds of the group `like` (to pair them)."""
    means = {r["config"]["seed"]: r["eval"]["mean"] for r in group}
    return np.array([means[r["config"]["seed"]] for r in (group if like is None else like)])


def stat(kind, x, minus=None, **keys):
    """One row: the mean of the per-seed values x (or of x - minus over the same seeds, with the exact sign-flip
    test's p) and its 95% t-interval; `keys` name it."""
    x = np.asarray(x, np.float64) - (0.0 if minus is None else np.asarray(minus, np.float64))
    lo, hi = t_interval(x)
    p = "" if minus is None else paired_permutation_test(x, np.random.default_rng(0))
    return {**dict.fromkeys(ROW_COLS, ""), **keys, "kind": kind, "n_seeds": len(x), "mean": float(x.mean()),
            "ci_lo": lo, "ci_hi": hi, "p": p}


def write_csv(path, cols, rows):
    """A CSV of the dicts `rows` in the columns `cols` (floats to 5 decimals), written atomically; "physics" is the
    world of the study in path's folder."""
    text, world = io.StringIO(), sweep_world(os.path.dirname(path)) or "-"
    cell = lambda v: run_all.fmt(v, 5) if isinstance(v, float) else str(v)
    rows = [dict(r, physics=world) for r in rows]
    csv.writer(text, lineterminator="\n").writerows([cols] + [[cell(r[c]) for c in cols] for r in rows])
    write_text(path, text.getvalue())


def write_report(out, name, title, rows):
    """study_NAME.csv (every row, with the world) and .md (a table per kind of row, in the columns it fills)."""
    world = sweep_world(out) or "-"
    write_csv(os.path.join(out, f"study_{name}.csv"), ("physics", *ROW_COLS), rows)
    md = run_all.smoke_line(out) + [f"# Study {name}: {title}", "", f"physics: {world}"]
    for kind in dict.fromkeys(r["kind"] for r in rows):
        these = [r for r in rows if r["kind"] == kind]
        cols = [c for c in ROW_COLS[1:] if any(r[c] != "" for r in these)]
        md += ["", f"## {kind}", ""] + run_all.md_table(
            cols, [[run_all.fmt(r[c], 4) if isinstance(r[c], float) else r[c] for c in cols] for r in these])
    write_text(os.path.join(out, f"study_{name}.md"), "\n".join(md) + "\n")
    return "\n".join(md)
