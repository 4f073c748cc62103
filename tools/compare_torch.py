"""tools/compare_torch.py -- dev only: the same SMAWM training step in PyTorch eager,
timed beside smawm.py's NumPy one (batch 1024, float32, forward + backward + Adam).

    python tools/compare_torch.py [threads]      # default 2, the machine's cores

Prints a note and exits 0 when torch is not installed: the project never needs it
and nothing imports this file. Run it in a scratch venv (`pip install torch`); the README
quotes its ratio.
"""
import os
import sys
import time

import numpy as np

BATCH, K, D, M, OBS = 1024, 3, 5, 10, 10


def torch_smawm(torch):
    """The 1590-parameter SMAWM as torch modules, and its loss on one batch."""
    nn, F = torch.nn, torch.nn.functional

    def mlp(sizes):                   # Linear -> LayerNorm -> ReLU per hidden layer, linear output
        layers = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers += [nn.LayerNorm(b), nn.ReLU()]
        return nn.Sequential(*layers)

    nets = nn.ModuleDict({"enc": mlp((OBS, 10, 10, K * D)), "edge": mlp((2 * D, 10, 10, M)),
                          "node": mlp((D + 1 + M, 10, 10, D)), "dec": mlp((K * D, 10, 10, OBS))})
    # ordered pairs (i -> j), sorted by receiver j, as in smawm.py
    sender = torch.tensor([i for j in range(K) for i in range(K) if i != j])
    receiver = torch.tensor([j for j in range(K) for i in range(K) if i != j])

    def loss(obs, a, next_obs):
        s = nets["enc"](obs).view(-1, K, D)                                   # (B, K, D)
        e = nets["edge"](torch.cat([s[:, sender], s[:, receiver]], dim=-1))   # (B, P, M)
        messages = e.view(-1, K, K - 1, M).sum(dim=2)                         # (B, K, M)
        delta_s = nets["node"](torch.cat([s, a, messages], dim=-1))           # (B, K, D)
        return (F.mse_loss(nets["dec"](s.reshape(-1, K * D)), obs)
                + F.mse_loss(nets["dec"]((s + delta_s).reshape(-1, K * D)), next_obs))
    return nets, loss


def main():
    threads = int(sys.argv[1]) if len(sys.argv) > 1 else (os.cpu_count() or 1)
    try:
        import torch
    except ImportError:
        print("compare_torch: torch is not installed; nothing to compare (skipped)")
        return 0
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))   # the project's root
    from extensions import bench
    import smawm

    torch.manual_seed(0)
    torch.set_num_threads(threads)
    nets, loss = torch_smawm(torch)
    n_params = sum(p.numel() for p in nets.parameters())
    assert n_params == smawm.SMAWM().param_breakdown()["total"] == 1590, n_params
    opt = torch.optim.Adam(nets.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.uniform(-2, 2, (BATCH, OBS)).astype(np.float32))
    next_obs = torch.from_numpy(rng.uniform(-2, 2, (BATCH, OBS)).astype(np.float32))
    a = torch.from_numpy(((rng.integers(0, 5, (BATCH, K, 1)) - 2) / 2).astype(np.float32))  # "index" encoding

    def step():
        opt.zero_grad(set_to_none=True)
        loss(obs, a, next_obs).backward()
        opt.step()

    times = []
    for r in range(8):                # the first round warms up
        t0 = time.perf_counter()
        for _ in range(50):
            step()
        times.append((time.perf_counter() - t0) / 50)
    torch_rate = BATCH / min(times[1:])
    numpy_rate = bench.train_step_rate()[0]   # BLAS threads as this process has them
    print(f"torch {torch.__version__} eager, {threads} thread(s): {torch_rate:,.0f} samples/s "
          f"({1e3 * BATCH / torch_rate:.2f} ms/step)")
    print(f"smawm.py NumPy (OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}): "
          f"{numpy_rate:,.0f} samples/s, {numpy_rate / torch_rate:.2f}x torch")
    return 0


if __name__ == "__main__":
    sys.exit(main())
