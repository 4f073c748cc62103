"""Batched particle worlds: MPE's simple_adversary and simple_tag in NumPy, B worlds at once.

A step runs MPE's phases (action force -> contact force -> integrate -> observe -> reward) in the "paper" world
(PettingZoo <= 1.22, the default) or "mpe2" (>= 1.23) on entities in MPE's order (adversaries, agents, landmarks)
kept world-last, (E, 2, B): each operation is one vector operation over all worlds."""
import os
import tempfile
import zipfile

import numpy as np

# --- Physics constants (MPE core.py) ---
DT = 0.1               # integration time step
DAMPING = 0.25         # fraction of velocity lost per step
MASS = 1.0             # every entity has unit mass
DEFAULT_ACCEL = 5.0    # force per unit action ("sensitivity") unless the scenario sets one
CONTACT_FORCE = 100.0  # stiffness of the soft contact
CONTACT_MARGIN = 1e-3  # softness k of the contact: penetration = k * softplus(-(dist - dmin) / k)
TINY = 1e-12           # guards divisions by a zero distance
SOFTPLUS_CUTOFF = -40.0  # softplus(x) = e^x < 5e-18 below this: no contact

# Discrete actions, in MPE's order (the paper swaps 3 and 4; MPE's order stands).
NONE, LEFT, RIGHT, DOWN, UP = range(5)
N_ACTIONS = 5
ACTION_VECTORS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.float64)  # (5, 2)

EPS = 0.2              # probability that an expert takes a uniform random action
COPY_PROB = 0.95       # spurious dataset: agent_1 copies agent_0's action this often
BENCH_STEPS = 100      # benchmark / dataset episode length
LEARNER = "agent_0"    # the agent whose observation the world models and PPO see
DATASET_SETTINGS = ("random", "spurious", "expert", "explore")
EXPLORE_EPS = 0.5      # "explore" dataset: the learner follows its goal, and acts at random this often
DATASET_FORMAT_VERSION = 2   # 2: datasets record the physics that made them
PHYSICS, DEFAULT_PHYSICS = ("paper", "mpe2"), "paper"  # the two integration orders (see integrate)


def _check(ok, arg, msg):
    """ValueError "arg: msg" unless ok. In code run every step msg is a function, called only on failure."""
    if not ok:
        raise ValueError(f"{arg}: {msg() if callable(msg) else msg}")


def check_physics(physics):
    """physics if it names one of the two worlds; ValueError otherwise."""
    _check(isinstance(physics, str) and physics in PHYSICS, "physics",
           lambda: f"expected one of {', '.join(map(repr, PHYSICS))}, got {physics!r}")
    return physics


# --- Physics: arrays are world-last, (entities, 2, B) ---
def contact_forces(delta, dmin, signs):
    """Soft contact forces (M, 2, B) on the M movable entities from the colliding pairs (a, b), a < b: delta
    (P, 2, B) = p_a - p_b, dmin (P, 1) = size_a + size_b, signs (M, P) +1 where m is pair p's a, -1 its b."""
    dist = np.sqrt(delta[:, 0] ** 2 + delta[:, 1] ** 2)                # (P, B)
    x = (dmin - dist) / CONTACT_MARGIN                                 # (P, B)
    # penetration k * softplus(x), softplus as np.logaddexp like MPE; below the cutoff, < 5e-18: no contact
    pen = np.where(x > SOFTPLUS_CUTOFF, np.logaddexp(0.0, x) * CONTACT_MARGIN, 0.0)   # (P, B)
    # Two entities at the same point have no direction to push along: MPE gives NaN, we give zero force.
    f = CONTACT_FORCE * delta / np.maximum(dist, TINY)[:, None] * pen[:, None]  # (P, 2, B) force on a
    return np.einsum("mp,pcb->mcb", signs, f)                          # +f on a, -f on b


def integrate(pos, vel, force, max_speed=None, physics=DEFAULT_PHYSICS):
    """One Euler step, in place, of the movable entities: pos, vel, force (M, 2, B), max_speed (M, 1, 1)|None.
    "paper" moves p with the NEW v (semi-implicit: a_t moves o_{t+1}), "mpe2" the OLD (a_t shows in o_{t+2})."""
    check_physics(physics)
    if physics == "mpe2":
        pos += vel * DT                                                # p += v_old * dt
    vel *= 1.0 - DAMPING
    vel += force * (DT / MASS)
    if max_speed is not None:                                          # rescale to max_speed, MPE's formula
        speed2 = vel[:, 0] ** 2 + vel[:, 1] ** 2                       # (M, B) squared speed
        over = speed2 > max_speed[:, 0] ** 2
        speed = np.sqrt(np.where(over, speed2, 1.0))[:, None]
        vel[...] = np.where(over[:, None], vel / speed * max_speed, vel)
    if physics == "paper":
        pos += vel * DT                                                # p += v_new * dt


def boundary_penalty(x):
    """simple_tag's penalty per coordinate x = |pos|: 0 below 0.9, (x - 0.9) * 10 below 1, else min(e^(2x-2), 10)."""
    far = np.minimum(np.exp(np.minimum(2.0 * x - 2.0, 3.0)), 10.0)  # exponent capped at 3 (e^3 > 10): no overflow
    return np.where(x >= 0.9, np.where(x < 1.0, (x - 0.9) * 10.0, far), 0.0)


def _check_actions(a, shape, what):
    """a as an array of integer action ids (in 0..4) of the given shape; ValueError naming what otherwise."""
    a = np.asarray(a)
    _check(a.dtype.kind in "iu", what, lambda: f"expected integer action ids, got dtype {a.dtype}")
    _check(a.shape == shape, what, lambda: f"expected shape {shape}, got {a.shape}")
    _check(not a.size or (a.min() >= 0 and a.max() < N_ACTIONS), what,
           lambda: f"action ids must be in 0..{N_ACTIONS - 1}, got values in {a.min()}..{a.max()}")
    return a


class ParticleEnv:
    """B worlds of one scenario; a subclass sets name, agents, n_adversaries, n_landmarks, size (E,), accel (N,),
    max_speed (N, 1, 1) or None, collide (E,) and the hooks _observe(i) (rows, 2, B), _reset_state, _rewards ->
    (adversaries', good agents'). State: read-only p_pos, p_vel (B, E, 2), goal (B,), views of _pos, _vel, _goal; t."""
    n_actions = N_ACTIONS

    def __init__(self, num_envs=1, max_steps=25, physics=DEFAULT_PHYSICS):
        for arg, n in (("num_envs", num_envs), ("max_steps", max_steps)):
            _check(isinstance(n, (int, np.integer)) and n >= 1, arg, f"expected an integer >= 1, got {n!r}")
        self.num_envs = B = int(num_envs)
        self.max_steps, self.physics = int(max_steps), check_physics(physics)   # physics: "paper" | "mpe2"
        self.n_agents = N = len(self.agents)
        self.n_entities = E = N + self.n_landmarks
        self.rng, self.t = np.random.default_rng(), 0
        self._pos, self._vel = np.zeros((E, 2, B)), np.zeros((E, 2, B))   # world-last
        self._goal_pos, self._goal = np.zeros((2, B)), np.zeros(B, dtype=np.int64)
        self.p_pos, self.p_vel = self._pos.transpose(2, 0, 1), self._vel.transpose(2, 0, 1)   # (B, E, 2)
        self.goal = self._goal[:]                                         # (B,) (0 in simple_tag)
        for view in (self.p_pos, self.p_vel, self.goal):
            view.flags.writeable = False
        a, b = np.triu_indices(E, k=1)
        keep = self.collide[a] & self.collide[b] & (a < N)   # colliding pairs a < b, a movable end: a an agent
        self._pair_a, self._pair_b = a[keep], b[keep]
        self._signs = np.eye(N, E)[:, self._pair_a] - np.eye(N, E)[:, self._pair_b]   # (N, P) +1 on a, -1 on b
        self._dmin = (self.size[self._pair_a] + self.size[self._pair_b])[:, None]   # (P, 1)
        self.observation_dims = {a: 2 * len(self._observe(i)) for i, a in enumerate(self.agents)}
        self.obs_slices = obs_slices(self.name)
        self.obs_total = sum(self.observation_dims.values())

    def _set_goal(self, goal):
        self._goal[:] = goal
        # Landmarks never move, so the goal row is set once per episode.
        self._goal_pos[:] = self._pos[self.n_agents + self._goal, :, np.arange(self.num_envs)].T

    def observe_joint(self):
        """Every agent's observation, world order: (B, obs_total) float32 (a transposed world-last array)."""
        obs = np.concatenate([self._observe(i) for i in range(self.n_agents)])   # (obs_total / 2, 2, B)
        return obs.reshape(self.obs_total, self.num_envs).astype(np.float32).T

    def reset_joint(self, seed=None):
        """New episode in every world; returns observe_joint(). seed=None continues the current generator."""
        self.rng = self.rng if seed is None else np.random.default_rng(seed)
        self._vel[:] = 0.0
        self._reset_state()
        self.t = 0
        return self.observe_joint()

    def step_joint(self, actions):
        """actions (B, N) int, world order -> (obs (B, obs_total) float32, rewards (B, N), truncated (B,))."""
        return self._step(_check_actions(actions, (self.num_envs, self.n_agents), "actions"))

    def _step(self, actions):
        if self.t >= self.max_steps:
            raise RuntimeError(f"episode over after max_steps={self.max_steps} steps; call reset()")
        N = self.n_agents
        force = self.accel[:, None, None] * ACTION_VECTORS[actions.T].transpose(0, 2, 1)  # accel_n dir(a_n) (N, 2, B)
        force += contact_forces(self._pos[self._pair_a] - self._pos[self._pair_b], self._dmin, self._signs)
        integrate(self._pos[:N], self._vel[:N], force, self.max_speed, self.physics)  # landmarks stay
        self.t += 1
        rew = np.empty((N, self.num_envs))
        rew[:self.n_adversaries], rew[self.n_adversaries:] = self._rewards()   # each broadcast over its agents
        return self.observe_joint(), rew.T.copy(), np.full(self.num_envs, self.t >= self.max_steps)

    def split(self, joint):
        """(B, obs_total) -> {agent: (B, obs_dim)} (views)."""
        return {a: joint[:, s] for a, s in self.obs_slices.items()}

    def reset(self, seed=None):
        """-> (obs {agent: (B, obs_dim) float32}, infos)."""
        return self.split(self.reset_joint(seed)), {a: {} for a in self.agents}

    def step(self, actions):
        """PettingZoo-parallel style: actions {agent: (B,) int} -> (obs, rewards, terms, truncs, infos)."""
        _check(isinstance(actions, dict), "actions",
               lambda: f"expected a dict {{agent name: (B,) int array}}, got {type(actions).__name__}")
        _check(actions.keys() == set(self.agents), "actions",
               lambda: f"keys must be exactly {list(self.agents)}; "
                       f"missing {[a for a in self.agents if a not in actions]}, "
                       f"unknown {[a for a in actions if a not in self.agents]}")
        joint = [_check_actions(actions[a], (self.num_envs,), f"actions[{a!r}]") for a in self.agents]
        obs, rew, trunc = self._step(np.array(joint).T)                   # (B, N) world order
        return (self.split(obs), {a: rew[:, i] for i, a in enumerate(self.agents)},
                {a: np.zeros(self.num_envs, dtype=bool) for a in self.agents},
                {a: trunc.copy() for a in self.agents}, {a: {} for a in self.agents})

    def set_state(self, p_pos, p_vel=None, goal=None):
        """Set p_pos, p_vel (B, E, 2) (landmarks' v = 0), goal (B,) (None: kept) in every world, t = 0; -> obs dict."""
        B, shape = self.num_envs, (self.num_envs, self.n_entities, 2)
        p_pos, p_vel = np.asarray(p_pos), np.zeros(shape) if p_vel is None else np.asarray(p_vel)
        for what, x in (("p_pos", p_pos), ("p_vel", p_vel)):
            _check(x.dtype.kind in "iuf", what, f"expected real numbers, got dtype {x.dtype}")
            _check(x.shape == shape, what, f"expected shape {shape} (num_envs, entities, 2), got {x.shape}")
            _check(np.all(np.isfinite(x)), what, "contains NaN or inf")
        _check(not np.any(p_vel[:, self.n_agents:]), "p_vel", "landmarks are fixed; their velocity must be 0")
        if goal is not None:
            _check(self.name == "simple_adversary", "goal", f"{self.name} has no goal; pass goal=None")
            goal = np.asarray(goal)
            _check(goal.dtype.kind in "iu" and goal.shape == (B,), "goal",
                   f"expected integer landmark indices of shape ({B},), got {goal.dtype}, shape {goal.shape}")
            _check(not np.any((goal < 0) | (goal >= self.n_landmarks)), "goal",
                   lambda: f"landmark indices must be in {{0, 1}}, got {np.unique(goal)}")
        self._pos[:], self._vel[:] = p_pos.transpose(1, 2, 0), p_vel.transpose(1, 2, 0)
        self._set_goal(self._goal if goal is None else goal)
        self.t = 0
        return self.split(self.observe_joint())


class SimpleAdversary(ParticleEnv):
    """Two good agents know which of two landmarks is the goal; the adversary does not and must guess it."""
    name, agents = "simple_adversary", ("adversary_0", "agent_0", "agent_1")
    n_adversaries, n_landmarks = 1, 2
    size, collide = np.array([0.15, 0.15, 0.15, 0.08, 0.08]), np.zeros(5, dtype=bool)
    accel, max_speed = np.full(3, DEFAULT_ACCEL), None

    def _observe(self, i):
        """Agent i's observation, everything relative to its own position p_i (rows, 2, B):
             the adversary:  [landmarks - p_i, others - p_i]           (8 values)
             a good agent:   [goal - p_i, landmarks - p_i, others - p_i] (10 values)"""
        N, p = self.n_agents, self._pos
        others = [p[j] for j in range(N) if j != i]
        goal = [] if i < self.n_adversaries else [self._goal_pos]
        return np.stack([*goal, *p[N:], *others]) - p[i]

    def _reset_state(self):
        self._pos[:] = self.rng.uniform(-1.0, 1.0, (self.num_envs, self.n_entities, 2)).transpose(1, 2, 0)
        self._set_goal(self.rng.integers(0, self.n_landmarks, self.num_envs))

    def _rewards(self):
        """-> r_adversary = -|p_adv - goal| (A, B);  r_good = -min_{good i} |p_i - goal| + |p_adv - goal| (B,)"""
        A, N = self.n_adversaries, self.n_agents
        d = self._pos[:N] - self._goal_pos                                 # (N, 2, B)
        dist = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)                        # (N, B) distance to the goal
        return -dist[:A], -dist[A:].min(0) + dist[:A].sum(0)              # the same for every good agent


class SimpleTag(ParticleEnv):
    """Three slower adversaries chase one faster good agent among two obstacles; everything collides."""
    name, agents = "simple_tag", ("adversary_0", "adversary_1", "adversary_2", "agent_0")
    n_adversaries, n_landmarks = 3, 2
    size, collide = np.array([0.075, 0.075, 0.075, 0.05, 0.2, 0.2]), np.ones(6, dtype=bool)
    accel, max_speed = np.array([3.0, 3.0, 3.0, 4.0]), np.array([1.0, 1.0, 1.0, 1.3])[:, None, None]   # (N, 1, 1)

    def _observe(self, i):
        """Agent i's observation (rows, 2, B): [v_i, p_i, landmarks - p_i, others - p_i, the other good agents' v]"""
        N, p, v = self.n_agents, self._pos, self._vel
        others = [p[j] - p[i] for j in range(N) if j != i]
        good_v = [v[j] for j in range(self.n_adversaries, N) if j != i]
        return np.stack([v[i], p[i], *(p[N:] - p[i]), *others, *good_v])

    def _reset_state(self):
        B, N = self.num_envs, self.n_agents
        self._pos[:N] = self.rng.uniform(-1.0, 1.0, (B, N, 2)).transpose(1, 2, 0)
        self._pos[N:] = self.rng.uniform(-0.9, 0.9, (B, self.n_landmarks, 2)).transpose(1, 2, 0)

    def _rewards(self):
        """-> r_adversary = 10 x (every touch of a good agent, by any adversary) (B,);
        r_good = -10 x (adversaries touching it) - sum over both axes of boundary_penalty(|p|) (G, B)"""
        A, N = self.n_adversaries, self.n_agents
        d = self._pos[None, :A] - self._pos[A:N, None]                     # (G, A, 2, B) p_a - p_g
        touch_dmin = self.size[:A, None] + self.size[A:N, None, None]      # (G, A, 1) size_a + size_g
        touch = (np.sqrt(d[:, :, 0] ** 2 + d[:, :, 1] ** 2) < touch_dmin).sum(1)   # (G, B) adversaries touching g
        bound = boundary_penalty(np.abs(self._pos[A:N]))                   # (G, 2, B)
        return 10.0 * touch.sum(0), -10.0 * touch - bound[:, 0] - bound[:, 1]


SCENARIOS = {"simple_adversary": SimpleAdversary, "simple_tag": SimpleTag}


def _scenario(name, arg="scenario"):
    """The scenario class called name; ValueError naming arg otherwise."""
    _check(name in SCENARIOS, arg, lambda: f"unknown environment {name!r}; expected one of {list(SCENARIOS)}")
    return SCENARIOS[name]


def make(name, num_envs=1, max_steps=25, physics=DEFAULT_PHYSICS):
    """num_envs worlds of scenario name ("simple_adversary" | "simple_tag") in physics ("paper" | "mpe2")."""
    return _scenario(name, "name")(num_envs=num_envs, max_steps=max_steps, physics=physics)


def obs_slices(scenario):
    """{agent: slice} of each agent's columns in the concatenated (world-order) observation."""
    dims = {"simple_adversary": (8, 10, 10), "simple_tag": (16, 16, 16, 14)}[_scenario(scenario).name]
    return {a: slice(int(e - d), int(e)) for a, d, e in zip(SCENARIOS[scenario].agents, dims, np.cumsum(dims))}


def learner_obs(joint_obs, scenario="simple_adversary"):
    """agent_0's observation (columns 8:18 in simple_adversary) from (..., obs_total)."""
    return joint_obs[..., obs_slices(scenario)[LEARNER]]


# --- Scripted experts (functions of the positions only: the same in both physics worlds) ---
def follow(delta):
    """The action reducing delta = target - self's larger axis (ties: x; dy = 0: down; 0: none). (..., 2) -> (...,)"""
    dx, dy = delta[..., 0], delta[..., 1]
    act_x = np.where(dx > 0, RIGHT, np.where(dx < 0, LEFT, NONE))
    return np.where(np.abs(dx) >= np.abs(dy), act_x, np.where(dy > 0, UP, DOWN)).astype(np.int64)


def epsilon_random(actions, rng, eps=EPS):
    """Each action replaced by a uniform random one with probability eps (both draws made whatever eps is)."""
    return np.where(rng.random(actions.shape) < eps, rng.integers(0, N_ACTIONS, actions.shape), actions)


def cooperative_expert(p_pos, agent, landmark, rng, eps=EPS, n_agents=3):
    """Agent ``agent`` (entity index) heads for its landmark (B,); eps-random. p_pos (B, E, 2) -> (B,)."""
    target = p_pos[np.arange(len(p_pos)), n_agents + np.asarray(landmark)]   # (B, 2)
    return epsilon_random(follow(target - p_pos[:, agent]), rng, eps)


def adversarial_expert(p_pos, rng, eps=EPS, adversary=0, n_adversaries=1, n_agents=3):
    """The adversary heads for the landmark nearest a good agent (its guess); eps-random. (B, E, 2) -> (B,)"""
    good, lms = p_pos[:, n_adversaries:n_agents], p_pos[:, n_agents:]    # (B, G, 2), (B, L, 2)
    d = good[:, :, None] - lms[:, None]                                  # (B, G, L, 2)
    nearest = np.einsum("bglc,bglc->bgl", d, d).min(1).argmin(1)         # (B,) landmark; squared: same argmin
    return epsilon_random(follow(lms[np.arange(len(lms)), nearest] - p_pos[:, adversary]), rng, eps)


class Benchmark:
    """simple_adversary for the learner agent_0 alone; the others run experts on env.rng; all worlds auto-reset."""
    obs_dim, n_actions = 10, N_ACTIONS

    def __init__(self, num_envs=1, max_steps=BENCH_STEPS, eps=EPS, physics=DEFAULT_PHYSICS):
        self.env = make("simple_adversary", num_envs=num_envs, max_steps=max_steps, physics=physics)
        self.num_envs, self.max_steps, self.eps, self.physics = self.env.num_envs, max_steps, eps, self.env.physics

    def reset(self, seed=None):
        """-> obs (B, 10) float32; history: (o_{t-1}, joint a_{t-1}) of the last step, None at a start."""
        self.obs, self.history = learner_obs(self.env.reset_joint(seed)), None
        return self.obs

    def step(self, action):
        """action (B,) int -> (obs (B, 10) float32, reward (B,), done (B,), info {joint_action (B, 3)[, final_obs]})."""
        env = self.env
        action = _check_actions(action, (self.num_envs,), "action")
        joint = np.stack([adversarial_expert(env.p_pos, env.rng, self.eps), action,   # (B, 3) world order
                          cooperative_expert(env.p_pos, 2, 1 - env.goal, env.rng, self.eps)], axis=1)
        obs, rew, done = env._step(joint)
        self.history, self.obs = (self.obs, joint), learner_obs(obs)
        info = {"joint_action": joint}
        if done[0]:
            info["final_obs"] = self.obs
            self.reset()                                                 # self.obs: the new episode's first
        return self.obs, rew[:, 1].copy(), done, info


# Mean return +- 95% CI of scripted learners over 300 episodes, measured on MPE2: for physics="mpe2".
REFERENCE_RETURNS = {"random": (12.1, 2.4), "still": (20.4, 3.3), "follow_goal": (41.6, 3.6)}


def scripted_policy(name, rng=None, eps=0.0):
    """obs (B, 10) -> actions (B,): "random", "still" (none) or "follow_goal" (follow(goal - self), eps-random)."""
    _check(name in REFERENCE_RETURNS, "name",
           f"unknown scripted policy {name!r}; expected one of {list(REFERENCE_RETURNS)}")
    rng = np.random.default_rng() if rng is None else rng
    if name == "follow_goal":
        return lambda obs: epsilon_random(follow(obs[:, 0:2]), rng, eps) if eps > 0 else follow(obs[:, 0:2])
    return {"random": lambda obs: rng.integers(0, N_ACTIONS, len(obs)),
            "still": lambda obs: np.zeros(len(obs), dtype=np.int64)}[name]


def evaluate(policy_fn, n_episodes=300, seed=0, max_steps=BENCH_STEPS, eps=EPS, physics=DEFAULT_PHYSICS,
             pass_bench=False):
    """Returns (n_episodes,), one episode per world, of policy_fn(obs (B, 10)[, bench if pass_bench]) -> actions."""
    bench = Benchmark(num_envs=n_episodes, max_steps=max_steps, eps=eps, physics=physics)
    obs, returns = bench.reset(seed), np.zeros(n_episodes)
    for _ in range(max_steps):
        obs, reward, done, _ = bench.step(policy_fn(obs, bench) if pass_bench else policy_fn(obs))
        returns += reward
    return returns


def mean_ci(x):
    """(mean, half-width of the normal 95% confidence interval of the mean)."""
    x = np.asarray(x, dtype=np.float64)
    return float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x)))


# --- Offline datasets ---
def make_dataset(setting, n_episodes=1000, n_steps=BENCH_STEPS, seed=0, scenario="simple_adversary",
                 physics=DEFAULT_PHYSICS):
    """n_episodes episodes of n_steps, all at once: obs, next_obs (E, T, obs_total) (every agent's), actions,
    rewards (E, T, N), episode, goal (E,) (-1: none), positions (E, T+1, entities, 2), dtypes _ARRAY_KEYS."""
    _scenario(scenario)
    _check(setting in DATASET_SETTINGS, "setting",
           f"unknown dataset setting {setting!r}; expected one of {list(DATASET_SETTINGS)}")
    env = make(scenario, num_envs=n_episodes, max_steps=n_steps, physics=physics)
    _check(setting == "random" or scenario == "simple_adversary", "setting",
           f"{setting!r} is defined for simple_adversary only; {scenario} has 'random'")
    E, T, N, D = n_episodes, n_steps, env.n_agents, env.obs_total
    obs = np.empty((E, T + 1, D), np.float32)                             # o_0 .. o_T
    actions, rewards = np.empty((E, T, N), np.int8), np.empty((E, T, N), np.float32)
    positions = np.empty((E, T + 1, env.n_entities, 2), np.float32)
    obs[:, 0], positions[:, 0], rng = env.reset_joint(seed), env.p_pos, env.rng   # o_0 and the start
    for t in range(T):
        if setting in ("random", "spurious"):
            a = rng.integers(0, N_ACTIONS, (E, N))                       # adversary, agent_0, agent_1
            if setting == "spurious":                                     # agent_1 copies agent_0
                a[:, 2] = np.where(rng.random(E) < COPY_PROB, a[:, 1], a[:, 2])
        else:                                                             # the benchmark's experts
            a = np.stack([adversarial_expert(env.p_pos, rng),
                          cooperative_expert(env.p_pos, 1, env.goal, rng, EXPLORE_EPS if setting == "explore" else EPS),
                          cooperative_expert(env.p_pos, 2, 1 - env.goal, rng)], axis=1)
        obs[:, t + 1], rewards[:, t], _ = env._step(a)
        actions[:, t], positions[:, t + 1] = a, env.p_pos
    goal = env.goal.astype(np.int8) if scenario == "simple_adversary" else np.full(E, -1, np.int8)
    return {"obs": obs[:, :-1].copy(), "next_obs": obs[:, 1:].copy(), "actions": actions, "rewards": rewards,
            "episode": np.arange(E, dtype=np.int32), "goal": goal, "positions": positions,
            "format_version": DATASET_FORMAT_VERSION, "scenario": scenario, "setting": setting,
            "seed": int(seed), "physics": env.physics, "agents": tuple(env.agents),
            "obs_dims": tuple(env.observation_dims[a] for a in env.agents)}


_ARRAY_KEYS = {"obs": np.float32, "next_obs": np.float32, "actions": np.int8, "rewards": np.float32,
               "episode": np.int32, "goal": np.int8, "positions": np.float32}
_META = {"format_version": int, "scenario": str, "setting": str, "seed": int, "physics": str,  # as read back
         "agents": lambda a: tuple(map(str, a)), "obs_dims": lambda d: tuple(map(int, d))}


def write_atomic(path, write, binary=False):
    """The project's one file writer: write(f) fills PATH.XXXX.tmp beside path (a sweep can tell whose it is
    after a kill), then a rename puts it in place, readable by all (0644): no reader sees half a file."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        os.chmod(tmp, 0o644)                          # mkstemp's file is private (0600)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_dataset(path, data):
    """Write a dataset as .npz, atomically; fixed zip timestamps: the same data gives the same bytes."""
    _check_dataset(data, path)
    arrays = {k: np.asarray(data[k], order="C") for k in (*_ARRAY_KEYS, *_META)}   # C order: the same bytes

    def write(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as zf:
            for k, v in arrays.items():
                with zf.open(zipfile.ZipInfo(f"{k}.npy", (1980, 1, 1, 0, 0, 0)), "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, v, allow_pickle=False)
    write_atomic(path, write, binary=True)


def load_dataset(path):
    """A dataset written by save_dataset; ValueError if unreadable, of another version or inconsistent."""
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except Exception as e:  # missing, truncated, bad CRC, not a zip, pickled objects...
        raise ValueError(f"{path}: not a readable dataset file ({type(e).__name__}: {e})") from None
    _check("format_version" in raw, path, "no format_version; not a dataset written by save_dataset")
    version = raw["format_version"]
    ok = version.shape == () and version.dtype.kind in "iu" and int(version) == DATASET_FORMAT_VERSION
    _check(ok, path, f"dataset format version {version} is not the supported version {DATASET_FORMAT_VERSION}"
                     " (which records the physics world that made the data); regenerate the dataset")
    missing = [k for k in (*_ARRAY_KEYS, *_META) if k not in raw]
    _check(not missing, path, f"dataset lacks keys {missing}")
    data = {**{k: raw[k] for k in _ARRAY_KEYS}, **{k: read(raw[k]) for k, read in _META.items()}}
    _check_dataset(data, path)
    return data


def _check_dataset(data, where):
    """Shapes, dtypes and metadata consistent with the scenario; ValueError otherwise."""
    def need(ok, msg):
        _check(ok, where, f"inconsistent dataset: {msg}")
    scenario, physics = data.get("scenario"), data.get("physics")
    need(scenario in SCENARIOS, f"unknown scenario {scenario!r}")
    need(physics in PHYSICS, f"physics {physics!r} is not one of {PHYSICS}")
    cls = SCENARIOS[scenario]
    N, D = len(cls.agents), obs_slices(scenario)[cls.agents[-1]].stop
    need(tuple(data["agents"]) == cls.agents, f"agents {data['agents']} are not {cls.agents}")
    for k, dtype in _ARRAY_KEYS.items():
        found = np.asarray(data[k]).dtype
        need(found == dtype, f"{k} has dtype {found}, expected {np.dtype(dtype)}")
    need(data["obs"].ndim == 3, f"obs has shape {data['obs'].shape}, expected (episodes, steps, {D})")
    E, T = data["obs"].shape[:2]
    expected = {"obs": (E, T, D), "next_obs": (E, T, D), "actions": (E, T, N), "rewards": (E, T, N),
                "episode": (E,), "goal": (E,), "positions": (E, T + 1, N + cls.n_landmarks, 2)}
    for k, shape in expected.items():
        need(data[k].shape == shape, f"{k} has shape {data[k].shape}, expected {shape}")
    need(np.isin(data["actions"], range(N_ACTIONS)).all(), f"actions outside 0..{N_ACTIONS - 1}")


def load_or_make_dataset(path, setting, n_episodes=1000, n_steps=BENCH_STEPS, seed=0,
                         scenario="simple_adversary", physics=DEFAULT_PHYSICS):
    """The dataset at path if valid and made with these arguments (physics too); else make and save it."""
    check_physics(physics)
    if os.path.exists(path):
        try:
            data = load_dataset(path)
            wanted = {"setting": setting, "seed": int(seed), "scenario": scenario, "physics": physics,
                      "size": (n_episodes, n_steps)}
            found = {**data, "size": data["obs"].shape[:2]}
            differ = [f"{k} {found[k]!r}, not {wanted[k]!r}" for k in wanted if found[k] != wanted[k]]
            _check(not differ, path, lambda: f"made with other arguments ({'; '.join(differ)})")
            return data
        except ValueError as e:                                          # unreadable, or made otherwise
            print(f"[data] {e}; made again", flush=True)
    data = make_dataset(setting, n_episodes, n_steps, seed, scenario, physics)
    save_dataset(path, data)
    return data


# --- Rendering (matplotlib imported lazily: it is slow to import and only needed here) ---
GOOD_COLOR, ADVERSARY_COLOR = (0.35, 0.35, 0.85), (0.85, 0.35, 0.35)      # MPE's colours
LANDMARK_COLOR, GOAL_COLOR = (0.15, 0.15, 0.15), (0.15, 0.65, 0.15)


def render_world(ax, p_pos, goal=None, scenario="simple_adversary", lim=1.5, title=None):
    """Draw one world: p_pos (E, 2) in world order, goal landmark index or None; a ring marks agent_0.
    -> its circles (the entities in world order, then the ring), for an animation to move."""
    from matplotlib.patches import Circle
    cls, p_pos = SCENARIOS[scenario], np.asarray(p_pos)
    N, learner = len(cls.agents), cls.agents.index(LEARNER)
    colors = [ADVERSARY_COLOR] * cls.n_adversaries + [GOOD_COLOR] * (N - cls.n_adversaries)
    colors += [GOAL_COLOR if l == goal else LANDMARK_COLOR for l in range(cls.n_landmarks)]
    circles = [Circle((x, y), cls.size[e], color=colors[e], alpha=0.9, zorder=2 if e < N else 1)
               for e, (x, y) in enumerate(p_pos)]
    circles.append(Circle(tuple(p_pos[learner]), cls.size[learner], fill=False, edgecolor="k", linewidth=1.5,
                          zorder=3))
    for circle in circles:
        ax.add_patch(circle)
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xticks=[], yticks=[])
    if title:
        ax.set_title(title, fontsize=8)
    return circles


def save_episode_gif(path, positions, goal=None, scenario="simple_adversary", fps=10, lim=1.5, size=3.0, physics=None):
    """Write an episode, positions (T, E, 2), as an animated GIF (matplotlib + Pillow, no display)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from PIL import Image                # matplotlib's own dependency
    world = scenario if physics is None else f"{scenario}, {check_physics(physics)} physics"
    fig = Figure(figsize=(size, size * 1.15))
    FigureCanvasAgg(fig)                 # off-screen canvas: no pyplot, no display needed
    ax = fig.add_axes((0.05, 0.14, 0.9, 0.76))
    fig.text(0.5, 0.02, "red: adversary, blue: good agents,\ngreen: goal, ring: the learner (agent_0)",
             ha="center", va="bottom", fontsize=6)
    circles = render_world(ax, positions[0], goal, scenario, lim)       # the entities, then the learner's ring
    learner = SCENARIOS[scenario].agents.index(LEARNER)
    frames = []
    for t, p_pos in enumerate(positions):    # move the circles: clearing and redrawing the axes is slower
        for circle, xy in zip(circles, [*p_pos, p_pos[learner]]):
            circle.center = tuple(xy)
        ax.set_title(f"{world}, t = {t}", fontsize=8)
        fig.canvas.draw()
        rgb = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])
        frames.append(rgb.quantize(method=Image.FASTOCTREE))       # far faster than the default median cut
    frames[0].save(os.fspath(path), save_all=True, append_images=frames[1:], duration=1000 // fps, loop=0)
