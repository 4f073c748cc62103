"""tools/param_readings.py -- dev only: the natural readings of the paper's WM and their parameter counts.

    python tools/param_readings.py

The paper gives the WM 2,434 parameters; none of these readings reaches that (docs/choices.md says why
the project keeps 1,813). The extra options are counted, not built: PyTorch's second LSTM bias adds 4H, a
head that also predicts reward and done (as in the public MDRNN implementations) adds 2 (H + 1), and
one-hot actions widen the LSTM's input by K (n_actions - 1) values. Needs nothing beyond the project.
"""
import os
import sys
from itertools import product

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))   # the project's root
import baselines  # noqa: E402

PAPER_WM_PARAMS = 2434


def readings():
    """(reading, parameter count) for each combination of the three options."""
    cfg = baselines.MDRNNConfig()
    H, base = cfg.hidden, baselines.param_breakdown()["total"]
    onehot_inputs = cfg.n_agents * (cfg.n_actions - 1)               # the LSTM's extra input columns
    rows = []
    for onehot, biases, reward_done in product((False, True), (1, 2), (False, True)):
        n = base + (4 * H * onehot_inputs if onehot else 0) + (biases - 1) * 4 * H
        n += 2 * (H + 1) if reward_done else 0
        name = f"{'onehot' if onehot else 'index'} actions, {biases} LSTM bias{'es' if biases == 2 else ''}"
        rows.append((name + (", head + reward & done" if reward_done else ""), n))
    return rows


def main():
    print(f"Readings of the paper's WM count (paper: {PAPER_WM_PARAMS}):")
    for name, n in readings():
        print(f"  {name:<48} {n:5d}  ({n - PAPER_WM_PARAMS:+d})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
