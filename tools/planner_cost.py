"""tools/planner_cost.py -- dev only: where the planner's MPC step goes, against the simulator's, in one run.

    python tools/planner_cost.py            # one table: milliseconds per part and multiply-adds per column

One MPC step plans 100 worlds x 32 candidates = 3,200 rollouts, 12 steps each, 3 CEM iterations: 36 model
steps of 3,200 columns. This times one such model step of the planner (untrained: the cost is the same for any
weights), part by part, and of the two simulator references, then whole MPC steps of each.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))   # the project's root
import envs  # noqa: E402  (after the path: the project's root)
import smawm  # noqa: E402
from extensions import bench, mpc, planner  # noqa: E402
from extensions.planning import PLANNER, SIMULATORS, planner_config  # noqa: E402

WORLDS, CANDIDATES = 100, mpc.MPCConfig().candidates


def macs(mlp):
    """Multiply-adds per column of an MLP's linear layers."""
    return sum(a * b for a, b in zip(mlp.sizes[:-1], mlp.sizes[1:]))


def in_place_forward(mlp, P, X):
    """MLP.forward's output with each layer's bias, layer norm and ReLU done in place, no caches: what NumPy
    alone can save on the elementwise passes (the same numbers; main checks it)."""
    assert mlp.norm and mlp.act == "relu", "written for the planner's networks: layer norm and ReLU"
    for i, (W, b, g, beta) in enumerate(mlp.param_names):
        Z = P[W] @ X
        Z += P[b]
        if i < mlp.n_layers - 1:
            Z -= Z.mean(axis=0)
            Z *= 1.0 / np.sqrt(np.einsum("fn,fn->n", Z, Z) / len(Z) + smawm.LN_EPS)
            Z *= P[g]
            Z += P[beta]
            np.maximum(Z, 0, out=Z)
        X = Z
    return X


def main():
    smawm.keep_freed_memory()
    rng, B = np.random.default_rng(0), WORLDS * CANDIDATES
    m = planner.PlannerSMAWM(planner_config(PLANNER), seed=0)
    head = mpc.Head(envs.Benchmark.obs_dim, "ce", n_groups=2, hidden=PLANNER["opponent_hidden"], others=[0, 2])
    model = mpc.SMAWMModel(m, head)
    K, D, P = m.cfg.n_agents, m.cfg.latent_dim, len(m.sender)
    bench_env = envs.Benchmark(num_envs=B)
    obs = bench_env.reset(0).astype(np.float32)
    state = model.start(obs, obs, np.zeros((B, K), np.int64))[0]
    learner = rng.integers(0, envs.N_ACTIONS, B)
    s, joint = state[0], mpc._others_from(head, obs, learner, K)
    x_edge = rng.standard_normal((2 * D, P * B)).astype(np.float32)
    x_node = rng.standard_normal((m.node.sizes[0], K * B)).astype(np.float32)
    parts = {"opponent head (the others' actions)": (lambda: mpc._others_from(head, obs, learner, K), macs(head.net)),
             "edge network, 6 pairs": (lambda: m.edge.forward(m.P, x_edge), P * macs(m.edge)),
             "edge network, in place": (lambda: in_place_forward(m.edge, m.P, x_edge), P * macs(m.edge)),
             "node network, 3 agents": (lambda: m.node.forward(m.P, x_node), K * macs(m.node)),
             "transition, all of it": (lambda: m.transition(s, joint), P * macs(m.edge) + K * macs(m.node)),
             "decoder": (lambda: m.decode(s), macs(m.dec)),
             "reward (obs_reward)": (lambda: mpc.obs_reward(obs.astype(np.float64)), 0),
             "planner: one model step": (lambda: model.step(state, learner), None)}
    assert np.array_equal(in_place_forward(m.edge, m.P, x_edge), m.edge.forward(m.P, x_edge)[0])
    sims = {name: mpc.SimulatorModel(eps=eps) for name, eps in SIMULATORS.items()}
    for name, sim in sims.items():
        sim_state = sim.start(bench_env.env.p_pos, bench_env.env.p_vel, bench_env.env.goal)[0]
        parts[f"{name}: one model step"] = ((lambda sim=sim, st=sim_state: sim.step(st, learner)), None)
    print(f"one model step of {B:,} columns ({WORLDS} worlds x {CANDIDATES} candidates), best of 7")
    print(f"  {'part':40s} {'ms':>8s} {'MACs/column':>12s}")
    ms = {}
    for what, (fn, n) in parts.items():
        ms[what] = 1000 * bench.best_time(fn, 7)
        print(f"  {what:40s} {ms[what]:8.2f} {'' if n is None else f'{n:,}':>12s}")
    print("whole MPC steps (bench.planning_time, 100 worlds)")
    whole = {"planner": bench.planning_time(model)}
    whole.update({name: bench.planning_time(sim) for name, sim in sims.items()})
    for what, t in whole.items():
        print(f"  {what:40s} {t:8.1f} ms   {t / whole['mpc_sim_greedy']:.2f} x mpc_sim_greedy")
    sim_ms = ms["mpc_sim_greedy: one model step"]
    print(f"  model step alone: planner / mpc_sim_greedy {ms['planner: one model step'] / sim_ms:.2f} x")
    # a floor: the networks' multiply-adds at this machine's rate for the planner's widest layer, W (32, 32) @ X
    W, X = rng.standard_normal((32, 32)).astype(np.float32), rng.standard_normal((32, P * B)).astype(np.float32)
    rate = W.size * X.shape[1] / bench.best_time(lambda: W @ X, 7)
    per_column = macs(head.net) + P * macs(m.edge) + K * macs(m.node) + macs(m.dec)
    floor = 1000 * B * per_column / rate
    print(f"  matmul rate {rate / 1e9:.1f} G multiply-adds/s: the planner's {per_column:,} per column take "
          f"{floor:.2f} ms alone = {floor / sim_ms:.2f} x mpc_sim_greedy's model step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
