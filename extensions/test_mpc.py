"""Tests of the planning pieces: the observation reward, the model-predictive controller, the models it
plans with and the opponent and reward heads (mpc.py). Seeded, small, ~20 s."""
import numpy as np
import pytest

import baselines as bl
import envs
import smawm
from extensions.planner import PlannerConfig, PlannerSMAWM
from smawm import SMAWM, SMAWMConfig, grad_check

GRAD_TOL = 1e-6


def random_batch(rng, B=7, K=3, obs_dim=10):
    return (rng.uniform(-2, 2, (B, obs_dim)), rng.integers(0, 5, (B, K)),
            rng.uniform(-2, 2, (B, obs_dim)))


# ----------------------------------------------------------------------------------
# The observation reward
# ----------------------------------------------------------------------------------
from extensions import mpc   # noqa: E402


def test_cross_entropy_value_and_gradient():
    rng = np.random.default_rng(0)
    logits, y = rng.standard_normal((5, 6)), rng.integers(0, 5, 6)      # (C, N)
    loss, d = mpc.cross_entropy(logits, y)
    p = np.exp(logits) / np.exp(logits).sum(0)
    assert loss == pytest.approx(-np.log(p[y, np.arange(6)]).mean(), rel=1e-12)
    P = smawm.Params({"z": (5, 6)}, np.float64)
    P["z"] = logits
    errors = grad_check(lambda P: (lambda l, g: (l, {"z": g}))(*mpc.cross_entropy(P["z"], y)), P)
    assert errors["z"] < GRAD_TOL




def random_states(rng, B):
    pos = rng.uniform(-1.5, 1.5, (B, 5, 2))
    vel = np.concatenate([rng.uniform(-1, 1, (B, 3, 2)), np.zeros((B, 2, 2))], 1)
    return pos, vel, rng.integers(0, 2, B)


def test_obs_reward_equals_the_environment_reward_on_random_states():
    rng = np.random.default_rng(0)
    env = envs.make("simple_adversary", num_envs=200, max_steps=3)
    env.set_state(*random_states(rng, 200))
    for _ in range(3):
        obs, rew, _ = env.step_joint(rng.integers(0, 5, (200, 3)))
        got = mpc.obs_reward(envs.learner_obs(obs).astype(np.float64))
        # float32 observations: ~1e-7 of rounding, far below the rewards' spread (~1)
        np.testing.assert_allclose(got, rew[:, mpc.LEARNER_INDEX], atol=1e-5)
    assert rew[:, 1].std() > 0.3
    # and not merely the learner's own distance: agent_1 nearer the goal changes it
    assert np.abs(got - (-np.linalg.norm(envs.learner_obs(obs)[:, 0:2], axis=1))).max() > 0.1
    with pytest.raises(ValueError, match="obs"):
        mpc.obs_reward(np.zeros((3, 8)))


# ----------------------------------------------------------------------------------
# The controller
# ----------------------------------------------------------------------------------

def test_sample_sequences_follow_the_probabilities():
    probs = np.zeros((2, 3, 5))
    probs[0, :, 4] = 1.0
    probs[1] = [0.5, 0.5, 0, 0, 0]
    seqs = mpc.sample_sequences(probs, 4000, np.random.default_rng(0))
    assert seqs.shape == (2, 4000, 3)
    assert np.all(seqs[0] == 4)
    assert set(np.unique(seqs[1])) == {0, 1} and abs((seqs[1] == 0).mean() - 0.5) < 0.03


def test_mpc_simulator_beats_random_and_follow_goal():
    # In the default (paper) world, these 16 episodes: MPC 82, follow_goal 33, random 20
    # (MPE2's world: 72 / 38 / 21); the margins below are far inside both.
    n, seed = 16, 5
    cfg = mpc.MPCConfig()
    sim = mpc.evaluate(mpc.MPC(mpc.SimulatorModel(seed=1), cfg), n_episodes=n, seed=seed)
    again = mpc.evaluate(mpc.MPC(mpc.SimulatorModel(seed=1), cfg), n_episodes=n, seed=seed)
    np.testing.assert_array_equal(sim, again)                        # seeded
    follow = envs.evaluate(envs.scripted_policy("follow_goal"), n_episodes=n, seed=seed)
    rand = envs.evaluate(envs.scripted_policy("random", np.random.default_rng(0)), n_episodes=n, seed=seed)
    assert sim.mean() > follow.mean() + 5 and sim.mean() > rand.mean() + 15, (sim.mean(), follow.mean(), rand.mean())


def test_cem_is_no_worse_than_its_first_draw_on_the_same_state():
    bench = envs.Benchmark(num_envs=8)
    bench.reset(3)
    model = mpc.SimulatorModel(eps=0.0, seed=0)        # deterministic experts: returns comparable
    _, shoot = mpc.MPC(model, mpc.MPCConfig(horizon=5, candidates=16, iterations=1, seed=2)).plan(bench, 8)
    _, cem = mpc.MPC(model, mpc.MPCConfig(horizon=5, candidates=16, iterations=4, seed=2)).plan(bench, 8)
    assert np.all(cem >= shoot - 1e-12)


def test_simulator_model_plans_in_the_benchmarks_world():
    seqs = np.random.default_rng(0).integers(0, 5, (3, 4, 6))
    model = mpc.SimulatorModel(eps=0.0)
    returns = {}
    for physics in ("paper", "mpe2", "paper"):       # the same model, handed one world then the other
        bench = envs.Benchmark(num_envs=3, physics=physics)
        bench.reset(0)
        returns[physics] = model.returns(bench, seqs)
        assert model.env.physics == physics
    # the same states and sequences score differently in the two worlds
    assert not np.allclose(returns["paper"], returns["mpe2"])


def test_simulator_returns_are_the_true_returns_in_either_world():
    # eps = 0: the experts are deterministic, so the simulator's score of a sequence is
    # what the Benchmark itself pays for playing it
    seqs = np.random.default_rng(1).integers(0, 5, (4, 1, 5))
    for physics in envs.PHYSICS:
        bench = envs.Benchmark(num_envs=4, eps=0.0, physics=physics)
        bench.reset(2)
        predicted = mpc.SimulatorModel(eps=0.0).returns(bench, seqs)[:, 0]
        paid = sum(bench.step(seqs[:, 0, t])[1] for t in range(5))
        np.testing.assert_allclose(predicted, paid, rtol=1e-12)


class _Spy:
    """A controller and model that records the physics of every Benchmark it is handed."""
    def __init__(self):
        self.seen = set()

    def context(self, obs, bench):
        self.seen.add(bench.physics)
        return len(obs)

    def returns(self, W, seqs):
        return np.zeros(seqs.shape[:2])

    def act(self, obs, bench):
        self.seen.add(bench.physics)
        return np.zeros(len(obs), np.int64)


@pytest.mark.parametrize("physics", envs.PHYSICS)
def test_mpc_functions_hand_the_physics_on(physics):
    from extensions import bench as bench_py        # the timing harness (its name would shadow the tests' `bench` envs)
    runs = {"evaluate": lambda spy: mpc.evaluate(spy, n_episodes=2, max_steps=3, physics=physics),
            "action_sensitivity": lambda spy: mpc.action_sensitivity(spy, n_worlds=2, n_seqs=2, horizon=2,
                                                                     physics=physics),
            "planning_time": lambda spy: bench_py.planning_time(spy, mpc.MPCConfig(horizon=2, candidates=2),
                                                              n_worlds=2, n_steps=1, physics=physics)}
    for name, run in runs.items():
        spy = _Spy()
        run(spy)
        assert spy.seen == {physics}, name
    with pytest.raises(ValueError, match="physics: expected one of 'paper', 'mpe2'"):
        mpc.evaluate(_Spy(), n_episodes=2, max_steps=3, physics="newton")


class _Target:
    """A model whose return is the number of steps at which a sequence agrees with one
    hidden target sequence per world: the best sequence (return H) is known."""
    def __init__(self, target):
        self.target = target                                         # (W, H)

    def returns(self, context, seqs):
        return (seqs == self.target[:, None]).sum(-1).astype(float)    # (W, C)


def test_cem_refits_on_the_best_candidates():
    # 32 uniform draws of a 6-step sequence almost never hit the target (5^-6 each): the
    # first draw scores ~2-3 of 6. Refitted on the best quarter, CEM closes in on the target
    # within a few iterations; refitted on anything else it cannot.
    W, H = 16, 6
    target = np.random.default_rng(3).integers(0, 5, (W, H))
    model = _Target(target)
    first_draw = mpc.MPC(model, mpc.MPCConfig(horizon=H, candidates=32, iterations=1, seed=4)).plan(None, W)[1]
    first, best = mpc.MPC(model, mpc.MPCConfig(horizon=H, candidates=32, iterations=8, elite_frac=0.25,
                                               seed=4)).plan(None, W)
    assert np.all(first_draw < H)
    assert np.all(best == H)                                         # the target itself, in every world
    np.testing.assert_array_equal(first, target[:, 0])


class _Flat:
    """A model whose predicted return ignores the actions."""
    def context(self, obs, bench):
        return len(obs)

    def returns(self, W, seqs):
        return np.zeros(seqs.shape[:2])


def test_action_sensitivity_tells_a_responsive_model_from_a_flat_one():
    true = mpc.action_sensitivity(mpc.SimulatorModel(eps=0.0), n_worlds=6, n_seqs=16, horizon=4)
    assert true["corr"] == pytest.approx(1.0, abs=1e-9)                # the simulator against itself
    assert true["spread_model"] == pytest.approx(true["spread_sim"], rel=1e-9) and true["spread_sim"] > 0.05
    flat = mpc.action_sensitivity(_Flat(), n_worlds=6, n_seqs=16, horizon=4)
    assert flat["spread_model"] == 0.0 and np.isnan(flat["corr"])
    assert flat["spread_sim"] == pytest.approx(true["spread_sim"], rel=1e-12)    # same states and sequences
    for bad in (dict(n_seqs=1), dict(horizon=0), dict(n_worlds=2.5)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            mpc.action_sensitivity(_Flat(), **bad)


class _StateOffsets:
    """Each state's returns shifted by 10 x its index, the same spread within each: a spread over states
    would be large, the spread over a state's sequences is that of the first action."""

    def context(self, obs, bench):
        return len(obs)

    def returns(self, n_worlds, seqs):
        return 10.0 * np.arange(n_worlds)[:, None] + seqs[:, :, 0]


def test_action_sensitivity_spreads_over_each_states_sequences():
    got = mpc.action_sensitivity(_StateOffsets(), n_worlds=6, n_seqs=16, horizon=4)
    seqs = np.random.default_rng([0, 17]).integers(0, envs.N_ACTIONS, (6, 16, 4))    # the function's draw
    assert got["spread_model"] == pytest.approx(seqs[:, :, 0].std(1).mean(), rel=1e-12)
    assert got["spread_model"] < 2.0                              # not the spread across states (~17)


class _Reversed(mpc.SimulatorModel):
    """The true returns, negated: every ranking, of sequences and of first actions, upside down."""

    def returns(self, bench, seqs):
        return -super().returns(bench, seqs)


def test_action_sensitivity_scores_the_first_action_mpc_executes():
    kw = dict(n_worlds=6, n_seqs=40, horizon=4)
    assert mpc.action_sensitivity(mpc.SimulatorModel(eps=0.0), **kw)["first_agree"] == 1.0
    reversed_ = mpc.action_sensitivity(_Reversed(eps=0.0), **kw)
    assert reversed_["corr"] == pytest.approx(-1.0, abs=1e-9) and reversed_["first_agree"] == 0.0


def test_wm_model_scores_what_the_wm_predicts():
    r = np.random.default_rng(0)
    vcfg, mcfg = bl.VAEConfig(), bl.MDRNNConfig()
    wm = bl.WorldModel(bl.VAE(vcfg, bl.init_vae(vcfg, r, np.float64)), bl.MDRNN(mcfg, bl.init_mdrnn(mcfg, r, np.float64)))
    model = mpc.WMModel(wm)
    obs = envs.Benchmark(num_envs=3).reset(0)
    seqs = r.integers(0, 5, (3, 4, 6))
    got = model.returns(model.context(obs), seqs)                       # (3, 4)
    joint = np.zeros((3, 4, 6, 3), np.int64)                             # the others at "none"
    joint[..., 1] = seqs
    pred = wm.predict(np.repeat(obs, 4, 0), joint.reshape(12, 6, 3))      # (12, 6, 10)
    np.testing.assert_allclose(got, mpc.obs_reward(pred).sum(1).reshape(3, 4), rtol=1e-10)
    with pytest.raises(ValueError, match="WorldModel"):
        mpc.WMModel(SMAWM(seed=0))


def test_smawm_model_shapes_and_bad_input():
    plain = SMAWM(seed=0)
    obs = envs.Benchmark(num_envs=3).reset(0)
    seqs = np.random.default_rng(0).integers(0, 5, (3, 4, 6))
    head = mpc.Head(10, "ce", n_groups=2, others=[0, 2], seed=1)
    for model in (mpc.SMAWMModel(plain), mpc.SMAWMModel(plain, head)):
        assert model.returns(model.context(obs), seqs).shape == (3, 4)
    # "none" (no opponent head) is the plain transition with the others' actions at 0
    a = mpc.SMAWMModel(plain)
    s = plain.encode(obs)
    joint = np.zeros((3, 3), np.int64)
    joint[:, 1] = seqs[:, 0, 0]
    (s1, o1), obs1, joint1, reward = a.step(a.start(obs)[0], seqs[:, 0, 0])
    np.testing.assert_allclose(s1, plain.transition(s, joint), rtol=1e-6)
    np.testing.assert_array_equal(joint1, joint)
    np.testing.assert_allclose(obs1, plain.decode(s1), rtol=1e-6)
    np.testing.assert_allclose(reward, mpc.obs_reward(obs1.astype(np.float64)))
    # with a head, the others' actions are its most likely ones on each decoded step; rollout_obs steps it
    b = mpc.SMAWMModel(plain, head)
    rolled = mpc.rollout_obs(b, obs, seqs[:, 0, :3])
    state, o = b.start(obs)
    for t in range(3):
        joint = np.zeros((3, 3), np.int64)
        joint[:, 1], joint[:, [0, 2]] = seqs[:, 0, t], head.act(o)
        state, o, joint_t, _ = b.step(state, seqs[:, 0, t])
        np.testing.assert_array_equal(joint_t, joint)
        np.testing.assert_allclose(rolled[:, t], o)
    with pytest.raises(ValueError, match="others"):
        mpc.SMAWMModel(plain, "expected")
    with pytest.raises(ValueError, match="horizon"):
        mpc.MPCConfig(horizon=0)
    with pytest.raises(ValueError, match="bench"):
        mpc.SimulatorModel().context(obs, None)


# ----------------------------------------------------------------------------------
# The planning study's plan (its --quick run end to end is in test_studies.py)
# ----------------------------------------------------------------------------------

def test_planning_study_plan():
    import run_all
    from extensions import planning, studies
    full = run_all.in_world(studies.STUDY_FULL, "paper")
    # the planner's final numbers on test runs, its design chosen on validation runs: never the same seeds
    for plan, seeds, names in ((planning.plan_planning, list(range(10)), ["mpc_plan"]),
                               (planning.plan_planning_ablation, [100, 101, 102], list(planning.PLANNER_VARIANTS))):
        planned = [r["config"] for r in plan(full)]
        for sim in planning.SIMULATORS:
            assert [c["seed"] for c in planned if c["model"] == sim] == seeds
        check_planner_runs([c for c in planned if c["model"] not in planning.SIMULATORS], seeds, names)
        peek = {c["planner"]["compare_history"] for c in planned if "planner" in c}
        assert peek == {plan is planning.plan_planning}             # what the peek was worth: on test runs
    assert planning.SIMULATORS == {"mpc_sim": envs.EPS, "mpc_sim_greedy": 0.0}
    runs = planning.plan_planning_paper(full)
    models = [r["config"]["model"] for r in runs]
    assert len(runs) == 140 and models.count("mpc_sim") == 10 and models.count("others_kstep") == 30
    assert {m for m in models} == {"mpc_sim", "mpc_sim_greedy", "mpc_smawm", "mpc_smawm_none", "mpc_wm",
                                   "others_kstep"}
    assert len({r["id"] for r in runs}) == len(runs)
    assert {r["config"]["physics"] for r in runs} == {"paper"}      # every run in the world it was planned for
    main = {(r["config"]["model"], r["config"]["setting"], r["config"]["seed"]): r["config"]
            for r in run_all.plan_runs(run_all.SETTINGS, range(10), run_all.in_world(run_all.FULL, "paper"))}
    for r in runs:
        c = r["config"]
        if c["model"] not in ("mpc_sim", "mpc_sim_greedy", "mpc_wm"):   # Table 1's data and models of that seed
            sweep = main[("smawm", c["setting"], c["seed"])]
            assert c["data"] == sweep["data"] and c["smawm"] == sweep["smawm"] and c["train"] == sweep["train"]
        if c["model"] in ("others_kstep", "mpc_wm"):
            sweep = main[("wm", c["setting"], c["seed"])]
            assert c["data"] == sweep["data"] and all(c[k] == sweep[k] for k in planning.WM_KEYS)
    for r in runs:
        c = r["config"]
        if c["model"] == "others_kstep":         # the measurements: SMAWM and the WM on the same data, no MPC
            assert "mpc" not in c and "eval_episodes" not in c
            assert c["sensitivity"] == dict(n_worlds=50, n_seqs=64, horizon=mpc.MPCConfig().horizon)
            assert bl.VAEConfig(**c["vae"]) == bl.VAEConfig() and bl.MDRNNConfig(**c["mdrnn"]) == bl.MDRNNConfig()
        else:
            assert mpc.MPCConfig(**c["mpc"]) == mpc.MPCConfig()
        if c["model"] not in ("mpc_sim", "mpc_sim_greedy", "mpc_wm"):
            assert c["opponent"] == dict(hidden=[64, 64], epochs=20)          # an mpc.Head on the run's data
            assert SMAWMConfig(**c["smawm"]) == SMAWMConfig()          # the paper's 1590-parameter model
            assert c["heldout"].get("setting", "expert") == c["setting"]
            assert "ppo" not in c


def check_planner_runs(configs, seeds, names):
    """The planner rows `names` on `seeds`, each changing one ingredient from the base's."""
    from extensions import common, planning, studies
    by_model = {}
    for c in configs:
        by_model.setdefault(c["model"], []).append(c)
    assert {m: len(v) for m, v in by_model.items()} == {m: len(seeds) for m in names}
    import run_all
    full = run_all.in_world(studies.STUDY_FULL, "paper")
    base = common.specs(planning.planner_runs(full, ["mpc_plan"], [0]))[0]["config"]    # as planned (JSON)
    cfg = PlannerConfig(**base["smawm"])
    assert cfg.hidden == (32, 32) and cfg.rollout_steps == 10 and base["train"]["batch_size"] == 26
    assert (cfg.latent_dim, cfg.state_input, cfg.action_encoding) == (12, "markov", "onehot")
    assert [d["setting"] for d in base["planner"]["data"]] == ["random", "explore"]
    assert base["planner"]["opponent_data"]["setting"] == "explore" and base["planner"]["reward"] == "obs"
    assert base["eval_episodes"] == 200 and mpc.MPCConfig(**base["mpc"]) == mpc.MPCConfig()
    assert base["train"]["epochs"] == base["planner"]["epochs"] == 12 and base["planner"]["head_epochs"] == 20
    odd = run_all.in_world(dict(studies.STUDY_FULL, planner_epochs=3, head_epochs=5), "paper")   # each its own cap
    c = common.specs(planning.planner_runs(odd, ["mpc_plan"], [0]))[0]["config"]
    assert c["train"]["epochs"] == 3 and c["planner"]["head_epochs"] == 5
    for name, grp in by_model.items():
        c = grp[0]
        changed = {k for k in c["planner"] if c["planner"][k] != base["planner"][k]} - {"compare_history"}
        assert changed == set(planning.PLANNER_VARIANTS[name]), (name, changed)     # one ingredient
        assert (c["smawm"] == base["smawm"]) == (name not in ("mpc_plan_narrow", "mpc_plan_frame", "mpc_plan_k1",
                                                               "mpc_plan_index", "mpc_plan_latent5"))
        assert [g["seed"] for g in grp] == seeds
        assert c["train"]["epochs"] == c["planner"]["epochs"]


# ----------------------------------------------------------------------------------
# The planner's heads: the others' policies and the reward, learned
# ----------------------------------------------------------------------------------

@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_head_loss_grad_check(loss):
    r = np.random.default_rng(0)
    head = mpc.Head(6, loss, n_groups=2, hidden=(7, 5), seed=0, dtype=np.float64)
    X = r.standard_normal((6, 9))
    y = r.integers(0, 5, (2, 9)) if loss == "ce" else r.standard_normal(9)

    def f(P):
        P.zero_grad()
        return head.loss(X, y), {k: P.grad[k].copy() for k in P.names()}
    errors = grad_check(f, head.P)
    assert max(errors.values()) <= 1e-6, errors


def test_fit_opponent_imitates_the_experts_and_fit_reward_learns_the_reward():
    data = envs.make_dataset("explore", 200, 50, seed=3)
    held = envs.make_dataset("expert", 40, 50, seed=99)
    opp = mpc.fit_opponent(data, smawm.TrainConfig(epochs=8), hidden=(64, 64))
    assert list(opp.others) == [0, 2]
    acc = mpc.opponent_accuracy(opp, held)                               # eps-greedy bound ~0.84
    assert acc.shape == (2,) and acc[0] > 0.45 and acc[1] > 0.6, acc
    untrained = mpc.Head(10, "ce", n_groups=2, others=[0, 2])
    assert (mpc.opponent_accuracy(untrained, held) < 0.35).all()
    reward = mpc.fit_reward(data, smawm.TrainConfig(epochs=10))            # o_{t+1} -> the learner's r_t
    o = bl._learner_obs(held, "next_obs").reshape(-1, 10)
    r = held["rewards"][..., 1].reshape(-1)
    assert np.mean((reward.forward(o) - r) ** 2) < 0.1 * r.var()           # measured 0.05 x
    assert np.mean((mpc.Head(10, "mse").forward(o) - r) ** 2) > r.var()
    with pytest.raises(ValueError, match="data"):
        mpc.fit_reward({k: data[k] for k in ("obs", "actions", "next_obs")})
    with pytest.raises(ValueError, match="data"):
        mpc.fit_opponent({"obs": data["obs"]})
    with pytest.raises(ValueError, match="loss"):
        mpc.Head(3, "l1")


def test_fit_reward_reads_the_observation_after_the_step(monkeypatch):
    # r_t follows the step: o_{t+1}, the learner's columns, not o_t (which fits almost as well: 0.054 x var)
    data = envs.make_dataset("explore", 6, 20, seed=3)
    seen = {}
    monkeypatch.setattr(mpc.Head, "fit", lambda self, x, y, *args: seen.update(x=x, y=y))
    mpc.fit_reward(data)
    np.testing.assert_array_equal(seen["x"], smawm.dataset_arrays(data)[2])
    np.testing.assert_array_equal(seen["y"], data["rewards"][..., 1])


def test_planners_use_the_opponent_head_and_the_reward_head():
    obs = envs.Benchmark(num_envs=3).reset(0)
    opp = mpc.Head(10, "ce", n_groups=2, others=[0, 2], seed=1)
    reward = mpc.Head(10, "mse", seed=2)
    model = SMAWM(seed=0)
    planner = mpc.SMAWMModel(model, opp, reward=reward)
    s, o = planner.context(obs)
    a = np.array([1, 2, 3])
    joint = np.stack([opp.forward(obs).argmax(-1)[:, 0], a, opp.forward(obs).argmax(-1)[:, 1]], 1)
    s1 = model.transition(s, joint)
    np.testing.assert_allclose(planner.step((s, o), a)[0][0], s1, rtol=1e-6)
    seqs = a[:, None, None]                                              # (3, 1, 1): one step
    np.testing.assert_allclose(planner.returns((s, o), seqs)[:, 0], reward.forward(model.decode(s1)), rtol=1e-5)
    wm = bl.WorldModel(bl.VAE(bl.VAEConfig(), bl.init_vae(bl.VAEConfig(), np.random.default_rng(0))),
                       bl.MDRNN(bl.MDRNNConfig(), bl.init_mdrnn(bl.MDRNNConfig(), np.random.default_rng(1))))
    assert mpc.WMModel(wm, opp).returns(mpc.WMModel(wm).context(obs), seqs).shape == (3, 1)
    with pytest.raises(ValueError, match="opponent head"):
        mpc.SMAWMModel(model, mpc.Head(10, "ce", n_groups=2))
    with pytest.raises(ValueError, match="reward"):
        mpc.SMAWMModel(model, None, reward=opp)


def test_a_markov_planner_reads_the_last_step_as_the_learner_saw_it():
    bench = envs.Benchmark(num_envs=4)
    obs0 = bench.reset(0)
    assert bench.history is None
    model = PlannerSMAWM(PlannerConfig(action_encoding="index"), seed=0)
    planner = mpc.SMAWMModel(model)
    np.testing.assert_allclose(planner.context(obs0, bench)[0], model.encode(obs0))
    obs1, _, _, info = bench.step(np.array([1, 2, 3, 4]))
    prev, joint = bench.history
    np.testing.assert_array_equal(prev, obs0)
    np.testing.assert_array_equal(joint, info["joint_action"])
    own = np.zeros_like(joint)                           # its own a_{t-1}; the others "none" without a head
    own[:, mpc.LEARNER_INDEX] = [1, 2, 3, 4]
    np.testing.assert_allclose(planner.context(obs1, bench)[0], model.encode(obs1, obs0, own))
    assert not np.allclose(planner.context(obs1, bench)[0], model.encode(obs1))
    opp = mpc.Head(10, "ce", n_groups=2, others=[0, 2], seed=1)
    guessed = own.copy()
    guessed[:, [0, 2]] = opp.act(obs0)                   # the others' a_{t-1}: the head's guess on o_{t-1}
    assert (guessed != own).any() and (guessed != joint).any()
    np.testing.assert_allclose(mpc.SMAWMModel(model, opp).context(obs1, bench)[0],
                               model.encode(obs1, obs0, guessed))
    peek = mpc.SMAWMModel(model, opp, true_history=True)            # the true joint action: a peek
    np.testing.assert_allclose(peek.context(obs1, bench)[0], model.encode(obs1, obs0, joint))
    bench.history = (prev, np.where(own > 0, joint, (joint + 1) % 5))   # other true actions: no change
    np.testing.assert_allclose(planner.context(obs1, bench)[0], model.encode(obs1, obs0, own))
    with pytest.raises(ValueError, match="bench"):
        planner.context(obs1)
    short = envs.Benchmark(num_envs=2, max_steps=1)
    short.reset(0)
    short.step(np.zeros(2, np.int64))                                    # the episode ends: a new start
    assert short.history is None


def test_expert_opponent_reads_the_experts_off_the_learners_observation():
    # the experts depend only on relative positions, so o_t alone gives their greedy actions
    for physics in envs.PHYSICS:
        bench = envs.Benchmark(num_envs=500, eps=0.0, physics=physics)
        obs = bench.reset(3)
        for _ in range(4):
            obs, _, _, info = bench.step(np.random.default_rng(4).integers(0, 5, 500))
            p, goal, rng = bench.env.p_pos, bench.env.goal, np.random.default_rng(0)
            true = np.stack([envs.adversarial_expert(p, rng, 0.0),
                             envs.cooperative_expert(p, 2, 1 - goal, rng, 0.0)], 1)
            np.testing.assert_array_equal(mpc.ExpertOpponent().act(obs), true)


def test_the_simulator_plays_a_given_opponent_on_its_observation():
    bench = envs.Benchmark(num_envs=6)
    bench.reset(1)
    seqs = np.random.default_rng(2).integers(0, 5, (6, 8, 5))
    exact = mpc.SimulatorModel(eps=0.0).returns(bench, seqs)
    np.testing.assert_array_equal(mpc.SimulatorModel(others=mpc.ExpertOpponent()).returns(bench, seqs), exact)
    opp = mpc.Head(10, "ce", n_groups=2, others=[0, 2], seed=1)               # untrained: other actions
    assert not np.allclose(mpc.SimulatorModel(others=opp).returns(bench, seqs), exact)
    planner = mpc.SMAWMModel(SMAWM(seed=0), mpc.ExpertOpponent())
    assert planner.returns(planner.context(bench.reset(1)), seqs).shape == (6, 8)
    with pytest.raises(ValueError, match="others"):
        mpc.SimulatorModel(others="none")
