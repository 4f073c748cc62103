"""Model-predictive control for the benchmark's learner (the planning the paper left out).

Each step a model rolls C sequences of the learner's actions H steps ahead, scored with the benchmark reward;
the best one's first action is taken, then it re-plans (receding horizon). Random shooting draws uniformly; CEM
redraws from per-step categoricals refitted to the elite, batched over worlds x candidates. The controller uses
any model with `returns(context, seqs)`; the others' policies are an opponent Head.
"""
from dataclasses import dataclass

import numpy as np

import baselines
import envs
import smawm
from smawm import _check

LEARNER_INDEX = envs.SimpleAdversary.agents.index(envs.LEARNER)     # 1: agent_0 in world order


def _check_int(value, arg, least):
    ok = isinstance(value, (int, np.integer)) and value >= least
    _check(ok, arg, f"expected an int >= {least}, got {value!r}")


def obs_reward(obs):
    """The benchmark reward of the learner from its observation: (..., 10) -> (...)"""
    # -min(|goal - p_0|, |goal - p_1|) + |goal - p_adv|; agent_0 sees [goal, lm0, lm1, adversary, agent_1] - self,
    # so goal - self = o[0:2], goal - adversary = o[0:2] - o[6:8], goal - other = o[0:2] - o[8:10]
    obs = np.asarray(obs)
    _check(obs.shape[-1] == 10, "obs", f"expected the learner's 10 values (..., 10), got {obs.shape}")
    goal_self = obs[..., 0:2]
    goal_other = goal_self - obs[..., 8:10]
    goal_adv = goal_self - obs[..., 6:8]
    norm = lambda v: np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)
    return -np.minimum(norm(goal_self), norm(goal_other)) + norm(goal_adv)


# --- The controller ---
@dataclass(frozen=True)
class MPCConfig:
    """horizon H, candidates C per world, iterations (1 = random shooting, > 1 = CEM), elite_frac refitted on;
    smoothing: the uniform share mixed into the refitted categorical, so no action becomes impossible."""
    horizon: int = 12
    candidates: int = 32
    iterations: int = 3
    elite_frac: float = 0.125
    smoothing: float = 0.1
    seed: int = 0

    def __post_init__(self):
        for name in ("horizon", "candidates", "iterations"):
            _check_int(getattr(self, name), f"MPCConfig.{name}", 1)
        _check(0 < self.elite_frac <= 1, "MPCConfig.elite_frac", f"must be in (0, 1], got {self.elite_frac}")
        _check(0 <= self.smoothing <= 1, "MPCConfig.smoothing", f"must be in [0, 1], got {self.smoothing}")


def sample_sequences(probs, n, rng):
    """probs (W, H, 5) per-step categoricals -> n action sequences per world (W, n, H), inverse-CDF."""
    W, H, A = probs.shape
    u = rng.random((W, n, H, 1))
    cdf = np.cumsum(probs, -1)[:, None]                              # (W, 1, H, A)
    return np.minimum((cdf < u).sum(-1), A - 1)                      # (W, n, H)


class MPC:
    """act(obs, bench) -> the learner's actions (W,), from model.context(obs, bench) (what the model starts
    from) and model.returns(context, seqs (W, C, H)) -> predicted returns (W, C)."""

    def __init__(self, model, cfg=MPCConfig()):
        _check(isinstance(cfg, MPCConfig), "cfg", f"expected an MPCConfig, got {type(cfg).__name__}")
        self.model, self.cfg = model, cfg
        self.rng = np.random.default_rng([cfg.seed, 7])

    def plan(self, context, W):
        """-> (first actions (W,), best predicted returns (W,))"""
        cfg = self.cfg
        probs = np.full((W, cfg.horizon, envs.N_ACTIONS), 1.0 / envs.N_ACTIONS)
        n_elite = max(1, int(round(cfg.elite_frac * cfg.candidates)))
        best_ret, best_first = np.full(W, -np.inf), np.zeros(W, dtype=np.int64)     # the best so far per world
        rows = np.arange(W)
        for _ in range(cfg.iterations):
            seqs = sample_sequences(probs, cfg.candidates, self.rng)         # (W, C, H)
            ret = self.model.returns(context, seqs)                          # (W, C)
            top = ret.argmax(1)
            better = ret[rows, top] > best_ret
            best_ret = np.where(better, ret[rows, top], best_ret)
            best_first = np.where(better, seqs[rows, top, 0], best_first)
            if cfg.iterations > 1:                                            # CEM refit
                elite = np.argsort(-ret, axis=1)[:, :n_elite]                # (W, n_elite)
                e = seqs[rows[:, None], elite]                               # (W, n_elite, H)
                counts = (e[..., None] == np.arange(envs.N_ACTIONS)).mean(1)       # (W, H, 5)
                probs = (1 - cfg.smoothing) * counts + cfg.smoothing / envs.N_ACTIONS
        return best_first, best_ret

    def act(self, obs, bench):
        return self.plan(self.model.context(obs, bench), len(obs))[0]


# --- Heads learned for planning: the others' policies and the learner's reward ---
def cross_entropy(logits, targets):
    """Mean cross-entropy of logits (C, N) against integer targets (N,). -> (loss, dlogits (C, N))"""
    cols = np.arange(len(targets))
    log_p = smawm.log_softmax(logits)                                      # (C, N)
    loss = float(-log_p[targets, cols].mean())
    d = np.exp(log_p)                                                # softmax - onehot(target)
    d[targets, cols] -= 1.0
    return loss, d / len(targets)


HEAD_TRAIN = smawm.TrainConfig(epochs=10, batch_size=256, lr=3e-3, lr_final=3e-4)


class Head:
    """An MLP x (B, n_in) -> y fitted by minibatch Adam. loss "ce": n_groups categoricals over n_classes
    (y (B, n_groups) ints); "mse": one value (y (B,) floats). others: for an opponent head, the world-order
    indices of the agents its groups predict."""

    def __init__(self, n_in, loss, n_groups=1, n_classes=envs.N_ACTIONS, hidden=(64, 64), seed=0,
                 others=None, dtype=np.float32):
        _check(loss in ("ce", "mse"), "loss", f"expected 'ce' or 'mse', got {loss!r}")
        self.loss_kind, self.n_groups, self.n_classes = loss, n_groups, n_classes
        self.others = None if others is None else np.asarray(others)
        n_out = n_groups * n_classes if loss == "ce" else 1
        self.net = smawm.MLP("head", (n_in, *hidden, n_out))
        self.P = smawm.Params(self.net.shapes(), dtype)
        self.net.init(self.P, np.random.default_rng([seed, 19]))

    def act(self, obs):
        """An opponent head's most likely actions of the others: obs (B, 10) -> (B, n_groups) ints."""
        return self.forward(obs).argmax(-1)

    def forward(self, x):
        """x (B, n_in) -> logits (B, n_groups, n_classes) or values (B,)"""
        out = self.net.forward(self.P, np.asarray(x, self.P.dtype).T)[0]        # (n_out, B)
        return out[0] if self.loss_kind == "mse" else out.reshape(self.n_groups, self.n_classes, -1).transpose(2, 0, 1)

    def loss(self, X, y):
        """X (n_in, B), y (n_groups, B) ints or (B,) floats -> loss; its gradient is added into P.grad."""
        out, caches = self.net.forward(self.P, X)
        if self.loss_kind == "mse":
            loss, d_out = smawm.mse_loss(out, y[None])
        else:
            C = self.n_classes                                                  # (G*C, B) -> (C, G*B)
            logits = out.reshape(self.n_groups, C, -1).transpose(1, 0, 2).reshape(C, -1)
            loss, d = cross_entropy(logits, y.reshape(-1))
            d_out = d.reshape(C, self.n_groups, -1).transpose(1, 0, 2).reshape(out.shape)
        self.net.backward(self.P, d_out, caches)
        return loss

    def fit(self, x, y, train=HEAD_TRAIN, verbose=False, run_name="head"):
        """x (E, T, n_in), y (E, T, n_groups) or (E, T): split by episode, fitted on the training part.
        -> history {"train_loss", "val_loss"}"""
        rng = np.random.default_rng([train.seed, 23])
        tr, va = smawm.split_episodes(len(x), train.val_fraction, rng)
        rows = lambda ids, a: a[ids].reshape(-1, *a.shape[2:])
        X, Y, Xv, Yv = rows(tr, x).T.copy(), rows(tr, y).T.copy(), rows(va, x).T.copy(), rows(va, y).T.copy()
        if self.loss_kind == "ce":
            Y, Yv = Y.astype(np.int64), Yv.astype(np.int64)
        if not Xv.shape[1]:                     # no validation episodes: report the training set's loss
            Xv, Yv = X, Y

        def steps(epoch):
            perm = rng.permutation(X.shape[1])
            for start in range(0, len(perm), train.batch_size):
                b = perm[start:start + train.batch_size]
                self.P.zero_grad()
                yield (epoch + start / len(perm)) / train.epochs, self.loss(X[:, b], Y[..., b]), len(b)

        hist = {"train_loss": [], "val_loss": []}
        smawm.fit_loop(self.P, train, run_name, run_name, verbose, steps, lambda: {"loss": self.loss(Xv, Yv)}, hist)
        return hist


def fit_opponent(data, train=HEAD_TRAIN, hidden=(64, 64), seed=0, verbose=False):
    """The others' policies imitated from a dataset in which they act as in the benchmark (the expert or
    explore dataset): the learner's observation o_t (10,) -> the adversary's and agent_1's actions at t."""
    obs, actions, _ = smawm.dataset_arrays(data)
    others = [k for k in range(actions.shape[-1]) if k != LEARNER_INDEX]
    head = Head(obs.shape[-1], "ce", n_groups=len(others), hidden=hidden, seed=seed, others=others)
    head.fit(obs, actions[..., others], train, verbose, "opponent")
    return head


def fit_reward(data, train=HEAD_TRAIN, hidden=(64, 64), seed=0, verbose=False):
    """A learned reward, in place of obs_reward: the learner's observation after a step, o_{t+1} (10,) -> its
    reward r_t (data["rewards"]: every agent's, or the learner's alone). A model reads it on each decoded step."""
    _check(isinstance(data, dict) and "rewards" in data, "data", "expected a dataset dict with 'rewards'")
    next_obs = smawm.dataset_arrays(data)[2]                            # (E, T, 10)
    head = Head(next_obs.shape[-1], "mse", hidden=hidden, seed=seed)
    r = np.asarray(data["rewards"], np.float32)                         # every agent's (E, T, K), or (E, T)
    head.fit(next_obs, r[..., LEARNER_INDEX] if r.ndim == 3 else r, train, verbose, "reward")
    return head


def opponent_accuracy(head, data):
    """Per other agent (world order): the held-out share of actions the head's most likely one matches."""
    obs, actions, _ = smawm.dataset_arrays(data)
    pred = head.act(obs.reshape(-1, obs.shape[-1]))                                 # (N, K-1)
    return (pred == actions.reshape(-1, actions.shape[-1])[:, head.others]).mean(0)


class ExpertOpponent:
    """The benchmark's experts made greedy, read off the learner's observation (they depend only on relative
    positions): not learned, it isolates what a learned transition loses when the others' policies are known."""
    others = np.array([0, 2])                                        # adversary_0, agent_1

    def __init__(self):
        self.rng = np.random.default_rng(0)                      # the experts' eps draws, unused at eps 0

    def act(self, obs):
        """obs (B, 10) [goal, lm0, lm1, adversary, agent_1] - self -> (B, 2) the adversary's, agent_1's"""
        o = np.asarray(obs, np.float64)
        p_pos = np.zeros((len(o), 5, 2))                         # (B, E, 2) world order, the learner at 0
        p_pos[:, 0], p_pos[:, 2], p_pos[:, 3], p_pos[:, 4] = o[:, 6:8], o[:, 8:10], o[:, 2:4], o[:, 4:6]
        goal = np.linalg.norm(o[:, None, 0:2] - p_pos[:, 3:5], axis=-1).argmin(1)     # (B,) which landmark
        adv = envs.adversarial_expert(p_pos, self.rng, eps=0.0)
        other = envs.cooperative_expert(p_pos, 2, 1 - goal, self.rng, eps=0.0)
        return np.stack([adv, other], 1)


def _is_opponent(x):
    return isinstance(x, ExpertOpponent) or (isinstance(x, Head) and x.others is not None)


# --- Models ---
# Each model steps B worlds: start(...) -> (state, the learner's obs (B, 10)) and step(state, learner action
# (B,)) -> (state, obs, joint action (B, K), reward (B,)). MPC sums the rewards of candidate sequences
# (rollout_returns); dream.Dream steps the same models as an environment.
def rollout_obs(model, obs0, learner_actions):
    """The observations a model predicts open loop from obs0 (B, 10) under the learner's actions (B, k), the
    others' actions its own (an opponent head's on each predicted step): (B, k, 10)."""
    state, _ = model.start(obs0)
    predicted = []
    for t in range(learner_actions.shape[1]):
        state, obs, _, _ = model.step(state, learner_actions[:, t])
        predicted.append(obs)
    return np.stack(predicted, 1)


def rollout_returns(model, state, seqs):
    """seqs (W, C, H) -> the summed rewards (W, C); state: the model's state of the W*C rollouts."""
    W, C, H = seqs.shape
    learner = seqs.reshape(W * C, H)
    total = np.zeros(W * C)
    for t in range(H):
        state, _, _, reward = model.step(state, learner[:, t])
        total += reward
    return total.reshape(W, C)


class SimulatorModel:
    """The true simple_adversary (the upper bound): each world's state copied into scratch worlds of the
    Benchmark's own physics (another would be a subtly wrong model); the others play eps-greedy experts, or,
    given `others` (an opponent Head), that head's actions on the learner's observation."""

    def __init__(self, eps=envs.EPS, seed=0, others=None, physics=envs.DEFAULT_PHYSICS):
        _check(others is None or _is_opponent(others), "others", "expected None or an opponent head")
        self.eps, self.others, self.physics = eps, others, envs.check_physics(physics)
        self.rng, self.env = np.random.default_rng([seed, 11]), None          # env: scratch worlds, made on use

    def context(self, obs, bench):
        _check(isinstance(bench, envs.Benchmark), "bench",
               f"the simulator model needs the envs.Benchmark, got {type(bench).__name__}")
        return bench

    def returns(self, bench, seqs):
        src = bench.env
        rows = (np.repeat(x, seqs.shape[1], 0) for x in (src.p_pos, src.p_vel, src.goal))     # (W*C, ...)
        return rollout_returns(self, self.start(*rows, physics=bench.physics)[0], seqs)

    def start(self, p_pos, p_vel, goal, physics=None):
        """World states p_pos, p_vel (B, E, 2), goal (B,) of `physics` (default the model's) -> (state, obs (B, 10))"""
        physics = physics or self.physics
        if self.env is None or self.env.num_envs != len(goal) or self.env.physics != physics:
            # no time limit of its own: MPC and the Dream decide when a rollout ends
            self.env = envs.make("simple_adversary", num_envs=len(goal), max_steps=2 ** 62, physics=physics)
        self.env.set_state(p_pos, p_vel, goal)
        return (self.env,), envs.learner_obs(self.env.observe_joint())

    def step(self, state, learner_action):
        env = state[0]
        if self.others is None:
            adv = envs.adversarial_expert(env.p_pos, self.rng, self.eps)
            other = envs.cooperative_expert(env.p_pos, 2, 1 - env.goal, self.rng, self.eps)
            joint = np.stack([adv, learner_action, other], 1)
        else:
            joint = _others_from(self.others, envs.learner_obs(env.observe_joint()), learner_action, env.n_agents)
        obs, rew, _ = env.step_joint(joint)
        return state, envs.learner_obs(obs), joint, rew[:, LEARNER_INDEX]


def _others_from(opponent, obs, learner_action, n_agents):
    """The joint action (B, K): the learner's as given, the others' the opponent's (a Head's most likely,
    or ExpertOpponent's) on obs (B, 10); None: every other agent at "none"."""
    joint = np.zeros((len(learner_action), n_agents), np.int64)
    joint[:, LEARNER_INDEX] = learner_action
    if opponent is not None:
        joint[:, opponent.others] = opponent.act(obs)
    return joint


class _Learned:
    """What SMAWMModel and WMModel share: the context is W worlds' state, repeated for each world's C candidates."""

    def context(self, obs, bench=None):
        return self.start(obs)[0]

    def returns(self, context, seqs):
        return rollout_returns(self, tuple(np.repeat(x, seqs.shape[1], 0) for x in context), seqs)


class SMAWMModel(_Learned):
    """A trained SMAWM: s = enc(o_t), then latent steps; the others' actions from an opponent head (fit_opponent,
    or ExpertOpponent) on each decoded step, or "none" (others None); the reward obs_reward of each decoded step
    (the known reward function), or a learned reward's (fit_reward). true_history: the others' true a_{t-1} (a peek)."""

    def __init__(self, model, others=None, reward=None, true_history=False):
        _check(isinstance(model, smawm.SMAWM), "model", f"expected an SMAWM, got {type(model).__name__}")
        _check(others is None or _is_opponent(others), "others",
               "expected None (the others at 'none') or an opponent head (fit_opponent)")
        _check(reward is None or (isinstance(reward, Head) and reward.loss_kind == "mse"), "reward",
               "expected None (obs_reward) or a reward Head (fit_reward)")
        self.model, self.others, self.reward, self.true_history = model, others, reward, true_history

    def context(self, obs, bench=None):
        """-> (s (W, K*D), obs (W, 10)); a "markov" SMAWM also reads the last step as the learner saw it: o_{t-1}
        and its own a_{t-1} from the Benchmark's history, the others' a_{t-1} guessed by the opponent head on
        o_{t-1} ("none" without one), or their true ones with true_history."""
        if not self.model.reads_history:
            return self.start(obs)[0]
        _check(isinstance(bench, envs.Benchmark), "bench", "a 'markov' SMAWM reads the envs.Benchmark's history")
        if bench.history is None:                                            # an episode's first step
            return self.start(obs)[0]
        prev_obs, joint = bench.history
        if not self.true_history:
            joint = _others_from(self.others, prev_obs, joint[:, LEARNER_INDEX], self.model.cfg.n_agents)
        return self.start(obs, prev_obs, joint)[0]

    def start(self, obs, prev_obs=None, prev_actions=None):
        """obs o_t (B, 10); a "markov" SMAWM also reads o_{t-1} and joint a_{t-1} (None: a first step)."""
        history = (prev_obs, prev_actions) if self.model.reads_history else ()
        return (self.model.encode(obs, *history), obs), obs

    def step(self, state, learner_action):
        (s, o), m = state, self.model
        joint = _others_from(self.others, o, learner_action, m.cfg.n_agents)
        s = m.transition(s, joint)
        o = m.decode(s)
        reward = obs_reward(o.astype(np.float64)) if self.reward is None else self.reward.forward(o)
        return (s, o), o, joint, reward


class WMModel(_Learned):
    """The WM baseline: z = mu(o_t), h = c = 0 (as WorldModel.predict), LSTM steps with the others from an
    opponent head on each decoded step (None: "none"); obs_reward of each decoded mixture mean."""

    def __init__(self, model, others=None):
        _check(isinstance(model, baselines.WorldModel), "model",
               f"expected a baselines.WorldModel, got {type(model).__name__}")
        _check(others is None or _is_opponent(others), "others", "expected None or an opponent head (fit_opponent)")
        self.model, self.others = model, others

    def start(self, obs, prev_obs=None, prev_actions=None):
        """obs (B, 10) -> ((z, h, c, obs), obs); the WM reads no history (h = c = 0)."""
        z = self.model.encode(obs)
        h = np.zeros((len(z), self.model.mdrnn.cfg.hidden), z.dtype)
        return (z, h, np.zeros_like(h), obs), obs

    def step(self, state, learner_action):
        (z, h, c, o), mdrnn = state, self.model.mdrnn
        joint = _others_from(self.others, o, learner_action, mdrnn.cfg.n_agents)
        h, c = mdrnn.step(z, joint, h, c)
        z = mdrnn.predict_mean(h, z)
        o = self.model.vae.decode(z)
        return (z, h, c, o), o, joint, obs_reward(o.astype(np.float64))


# --- Why a model plans well or badly: a planner can only choose among sequences its model tells apart
def action_sensitivity(model, n_worlds=50, n_seqs=64, horizon=12, warmup=5, seed=0, physics=envs.DEFAULT_PHYSICS):
    """Random sequences scored by the model and the simulator (greedy experts) from n_worlds states `warmup`
    follow-goal steps in -> {"spread_model", "spread_sim": mean over states of the std over sequences of the
    predicted / true return; "corr": mean over states of their correlation; "first_agree": over the states where
    one first action has the best true mean return, the share where the model's is the same (chance 1/5)}."""
    for name, value, least in (("n_worlds", n_worlds, 1), ("n_seqs", n_seqs, 2), ("horizon", horizon, 1),
                               ("warmup", warmup, 0)):
        _check_int(value, name, least)
    bench = envs.Benchmark(num_envs=n_worlds, physics=physics)
    obs = bench.reset(seed)
    for _ in range(warmup):
        obs, *_ = bench.step(envs.follow(obs[:, :2]))
    seqs = np.random.default_rng([seed, 17]).integers(0, envs.N_ACTIONS, (n_worlds, n_seqs, horizon))
    true = SimulatorModel(eps=0.0).returns(bench, seqs)                   # (W, C)
    pred = model.returns(model.context(obs, bench), seqs)                 # (W, C)
    dt, dp = true - true.mean(1, keepdims=True), pred - pred.mean(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):                  # a flat model: corr undefined
        corr = (dt * dp).sum(1) / np.sqrt((dt ** 2).sum(1) * (dp ** 2).sum(1))
    first = seqs[:, :, 0, None] == np.arange(envs.N_ACTIONS)              # (W, C, 5) which first action
    by_first = lambda ret: np.where(first.any(1), (ret[..., None] * first).sum(1) / first.sum(1).clip(1),
                                    -np.inf)                      # (W, 5) the mean return per first action
    pred_first, true_first = by_first(pred), by_first(true)
    top2 = np.sort(true_first, axis=1)[:, -2:]
    decided = top2[:, 1] > top2[:, 0] + 1e-9                      # one best true first action: actions matter
    same = pred_first.argmax(1) == true_first.argmax(1)
    return {"spread_model": float(pred.std(1).mean()), "spread_sim": float(true.std(1).mean()),
            "corr": float(np.nanmean(corr)) if np.isfinite(corr).any() else float("nan"),
            "first_agree": float(same[decided].mean()) if decided.any() else float("nan")}


def evaluate(controller, n_episodes=100, seed=0, max_steps=envs.BENCH_STEPS, eps=envs.EPS,
             physics=envs.DEFAULT_PHYSICS):
    """Per-episode returns (n_episodes,) of an MPC controller: envs.evaluate's episodes and expert draws."""
    return envs.evaluate(controller.act, n_episodes, seed, max_steps, eps, physics, pass_bench=True)
