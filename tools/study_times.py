"""tools/study_times.py -- dev only: where a study's time went, from its finished runs' own timings.

    python tools/study_times.py results/paper/studies/imagination     # a study's folder (or a run_all --out)

Each run's result file holds its seconds ("times": "total" and its parts). This sums them by model: runs, the
mean and the sum of their totals, and the mean of each part. The study ran them two at a time on a 2-core
machine, so its wall time is about half the sum when nothing else ran. A resumed study's wall time is
printed in pieces; this adds its runs up whatever sessions they ran in.
"""
import glob
import json
import os
import sys


def main(folder):
    paths = sorted(glob.glob(os.path.join(folder, "runs", "*.json")))
    if not paths:
        print(f"no runs in {os.path.join(folder, 'runs')}", file=sys.stderr)
        return 2
    by_model = {}
    for path in paths:
        with open(path) as f:
            r = json.load(f)
        by_model.setdefault(r["config"]["model"], []).append(r["times"])
    print(f"{'model':28s} {'runs':>5s} {'mean s':>8s} {'sum min':>8s}  mean s of each part")
    for model, times in by_model.items():
        totals = [t["total"] for t in times]
        parts = {k: sum(t.get(k, 0.0) for t in times) / len(times) for k in times[0] if k != "total"}
        print(f"{model:28s} {len(times):5d} {sum(totals) / len(totals):8.1f} {sum(totals) / 60:8.1f}  "
              + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))
    total = sum(t["total"] for times in by_model.values() for t in times)
    print(f"{'all runs':28s} {len(paths):5d} {'':8s} {total / 60:8.1f}  (two at a time: about {total / 120:.0f} min)")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
