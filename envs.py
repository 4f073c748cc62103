"""Batched particle worlds: MPE's simple_adversary and simple_tag in NumPy.

The Multi-Agent Particle Environment (MPE, now PettingZoo / MPE2) moves round
particles on a plane. Every step each movable particle feels a force (its action
times its acceleration, plus soft contact forces from particles it overlaps) and
is integrated with Euler steps and linear damping. This file holds:

  * the physics (``integrate``, ``contact_forces``) -- a few lines of array code;
  * the two scenarios, batched over B independent worlds (``make("simple_adversary"
    | "simple_tag", num_envs=B)``), with a PettingZoo-parallel-style dict interface
    (``reset``/``step``) and a faster array interface (``reset_joint``/``step_joint``);
  * scripted experts (``follow``, ``cooperative_expert``, ``adversarial_expert``);
  * ``Benchmark``: simple_adversary seen by one learner (agent_0) while the other
    two agents run the experts -- the single-agent environment PPO is trained on;
  * the offline datasets (``make_dataset``, ``save_dataset``, ``load_dataset``);
  * rendering (``render_world``, ``save_episode_gif``).

Two physics worlds, chosen with ``physics=`` wherever a world is made. They differ
only in the order of the integration step (see ``integrate``):
  "paper" (the default)  PettingZoo <= 1.22, the paper's simple_adversary_v2: the
                         velocity is updated first and the position moves with the
                         NEW velocity (semi-implicit Euler), so an action already
                         moves the next observation;
  "mpe2"                 PettingZoo >= 1.23 and MPE2 today: the position moves with the
                         OLD velocity first (explicit Euler), so an action first shows
                         one step later.

Entities are always in MPE's world order: agents first (adversaries before good
agents), then landmarks. The state is exposed as (B, entities, 2) arrays
(``env.p_pos``, ``env.p_vel``) but kept "world-last", (entities, 2, B), so that
each operation of a step is one long contiguous vector operation over the worlds.
State is float64 (as in MPE), observations float32 (MPE casts them). Every random
draw goes through an explicit ``np.random.Generator``.

Parity: replaying recorded episodes reproduces their observations and rewards to
float32 precision -- "paper" those recorded from pettingzoo==1.22.3
(fixtures/pz122_*.npz), "mpe2" those recorded from MPE2 (fixtures/mpe2_*.npz).
(simple_tag agrees to 1e-23 rather than exactly: we skip the softplus of pairs far
from contact, see ``softplus``.)
"""
import os
import tempfile
import warnings
import zipfile

import numpy as np

# --------------------------------------------------------------------------
# Physics constants (MPE core.py)
# --------------------------------------------------------------------------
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

# Experts, benchmark and datasets
EPS = 0.2              # probability that an expert takes a uniform random action
COPY_PROB = 0.95       # spurious dataset: agent_1 copies agent_0's action this often
BENCH_STEPS = 100      # benchmark / dataset episode length
LEARNER = "agent_0"    # the agent whose observation the world models and PPO see
DATASET_SETTINGS = ("random", "spurious", "expert")
DATASET_FORMAT_VERSION = 2   # 2: datasets record the physics that made them

# The two integration orders (see integrate); "paper" is the world the paper ran in.
PHYSICS = ("paper", "mpe2")
DEFAULT_PHYSICS = "paper"


# --------------------------------------------------------------------------
# Physics. Arrays here are "world-last": (entities, 2, B), so that every
# operation is a long contiguous vector operation over the B worlds.
# --------------------------------------------------------------------------
def softplus(x):
    """log(1 + e^x), i.e. np.logaddexp(0, x) as MPE writes it.

    Evaluated only where x > SOFTPLUS_CUTOFF: below it softplus(x) = e^x < 5e-18,
    taken as 0 (contact forces change by < 1e-18). The log/exp over every pair of
    every world would otherwise be the costliest part of a step.
    """
    out = np.zeros(x.shape)
    near = x > SOFTPLUS_CUTOFF
    out[near] = np.logaddexp(0.0, x[near])
    return out


def pair_geometry(pos, pair_a, pair_b):
    """delta = p_a - p_b (P, 2, B) and dist = |delta| (P, B) for the listed pairs; pos (E, 2, B)."""
    delta = pos[pair_a] - pos[pair_b]                                  # (P, 2, B)
    return delta, np.sqrt(delta[:, 0] ** 2 + delta[:, 1] ** 2)


def contact_forces(delta, dist, dmin, signs):
    """Soft contact forces between colliding entities.

    delta, dist: pair_geometry of the colliding unordered pairs (a, b), a < b;
    dmin (P, 1) = size_a + size_b; signs (M, P): +1 where movable entity m is the
    ``a`` of pair p, -1 where it is the ``b``, else 0. Returns the force on the M
    movable entities (M, 2, B). We work on the list of P pairs rather than a full
    (E, E) matrix: the same computation without the self-pairs, the duplicated
    (b, a) half and the landmark-landmark pairs.
    """
    k = CONTACT_MARGIN
    pen = softplus((dmin - dist) / k) * k                              # (P, B) soft penetration depth
    # Two entities at exactly the same point have no direction to push along:
    # MPE would produce NaN there; we push with zero force instead.
    f = CONTACT_FORCE * delta / np.maximum(dist, TINY)[:, None] * pen[:, None]  # (P, 2, B) force on a
    return np.einsum("mp,pcb->mcb", signs, f)                          # +f on a, -f on b


def check_physics(physics):
    """physics if it names one of the two worlds; ValueError otherwise."""
    if not isinstance(physics, str) or physics not in PHYSICS:
        raise ValueError(f"physics: expected one of {', '.join(map(repr, PHYSICS))}, got {physics!r}")
    return physics


def integrate(pos, vel, force, max_speed=None, physics=DEFAULT_PHYSICS):
    """One integration step of the movable entities, in place.

    pos, vel, force (M, 2, B); max_speed (M, 1, 1) (np.inf: no limit), or None.
    The two worlds run the same four updates in a different order:

        "paper" (PettingZoo <= 1.22)      "mpe2" (PettingZoo >= 1.23, MPE2)
                                          p += v * dt       (old velocity)
        v *= 1 - damping                  v *= 1 - damping
        v += F / m * dt                   v += F / m * dt
        clamp |v| to max_speed            clamp |v| to max_speed
        p += v * dt       (new velocity)

    So in the paper's world the action a_t already moves o_{t+1}; in MPE2's it
    first shows in o_{t+2}.
    """
    check_physics(physics)
    if physics == "paper":
        _update_velocity(vel, force, max_speed)
        pos += vel * DT
    else:
        pos += vel * DT
        _update_velocity(vel, force, max_speed)


def _update_velocity(vel, force, max_speed):
    """Damping, then the force, then the speed limit: vel (M, 2, B) in place."""
    vel *= 1.0 - DAMPING
    vel += force * (DT / MASS)                                         # = (force / mass) * dt, as MASS = 1
    if max_speed is not None:
        speed2 = vel[:, 0] ** 2 + vel[:, 1] ** 2                       # (M, B) squared speed
        over = speed2 > max_speed[:, 0] ** 2
        if over.any():                                                 # rescale to max_speed, MPE's formula
            speed = np.sqrt(np.where(over, speed2, 1.0))[:, None]
            vel[...] = np.where(over[:, None], vel / speed * max_speed, vel)


def boundary_penalty(x):
    """simple_tag's penalty for leaving the arena, per coordinate x = |pos|:
    0 below 0.9, (x - 0.9) * 10 below 1.0, else min(exp(2x - 2), 10)."""
    pen = np.zeros(x.shape)
    out = x >= 0.9
    if out.any():                                    # usually nobody is near the edge
        xo = x[out]
        # (the exponent is capped at 3: e^3 > 10 already, and it avoids overflow warnings)
        pen[out] = np.where(xo < 1.0, (xo - 0.9) * 10.0, np.minimum(np.exp(np.minimum(2.0 * xo - 2.0, 3.0)), 10.0))
    return pen


# --------------------------------------------------------------------------
# Input checks (cheap: they run every step)
# --------------------------------------------------------------------------
def _check_actions(a, shape, what, check_range=True):
    a = np.asarray(a)
    if a.dtype.kind not in "iu":
        raise ValueError(f"{what}: expected integer action ids, got dtype {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"{what}: expected shape {shape}, got {a.shape}")
    # Viewed as unsigned, negative ids wrap to huge numbers: one max() checks both bounds.
    if check_range and a.size and a.view(a.dtype.str.replace("i", "u")).max() >= N_ACTIONS:
        raise ValueError(f"{what}: action ids must be in 0..{N_ACTIONS - 1}, "
                         f"got values in {a.min()}..{a.max()}")
    return a


def _check_state(x, shape, what):
    x = np.asarray(x)
    if x.dtype.kind not in "iuf":
        raise ValueError(f"{what}: expected real numbers, got dtype {x.dtype}")
    if x.shape != shape:
        raise ValueError(f"{what}: expected shape {shape} (num_envs, entities, 2), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{what}: contains NaN or inf")
    return x


# --------------------------------------------------------------------------
# Environments
# --------------------------------------------------------------------------
class ParticleEnv:
    """B independent worlds of one scenario (the subclasses are the scenarios).

    physics ("paper" | "mpe2") chooses the integration order, see integrate.
    Readable state, world order, landmarks included (read-only views; change it
    with reset or set_state):
      p_pos (B, E, 2), p_vel (B, E, 2) float64; goal (B,) (simple_adversary);
      t, the number of steps taken in the current episode.
    Internally the state lives "world-last" in one table (rows, 2, B) whose rows
    are the positions, the velocities, the goal position and a row of zeros;
    every observation entry is the difference of two rows of this table.
    """
    name = None
    agents = ()          # names in world order, adversaries first
    n_adversaries = 0
    n_landmarks = 0
    size = None          # (E,)
    accel = None         # (n_agents,)
    max_speed = None     # (n_agents,), np.inf = no limit; None: nothing limited
    collide = None       # (E,) bool
    n_actions = N_ACTIONS

    def __init__(self, num_envs=1, max_steps=25, physics=DEFAULT_PHYSICS):
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: expected an integer >= 1, got {num_envs!r}")
        if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps: expected an integer >= 1, got {max_steps!r}")
        self.num_envs = B = int(num_envs)
        self.max_steps = int(max_steps)
        self.physics = check_physics(physics)                            # "paper" | "mpe2"
        self.n_agents = N = len(self.agents)
        self.entities = tuple(self.agents) + tuple(f"landmark_{i}" for i in range(self.n_landmarks))
        self.n_entities = E = len(self.entities)
        self.movable = np.arange(E) < N                                   # (E,) only agents move
        self.rng = np.random.default_rng()
        self.t = 0

        # The state table (2E + 2, 2, B): positions, velocities, goal position, zeros.
        self._table = np.zeros((2 * E + 2, 2, B))
        self._pos, self._vel = self._table[:E], self._table[E:2 * E]      # (E, 2, B) views
        self._goal_pos = self._table[2 * E]                               # (2, B) view
        self._goal = np.zeros(B, dtype=np.int64)

        # Action forces: _fx[5 n + a], _fy[5 n + a] = force on agent n under action a.
        self._fx = (self.accel[:, None] * ACTION_VECTORS[None, :, 0]).ravel()   # (N * 5,)
        self._fy = (self.accel[:, None] * ACTION_VECTORS[None, :, 1]).ravel()
        self._action_offset = (N_ACTIONS * np.arange(N))[:, None]              # (N, 1)
        self._max_speed = None if self.max_speed is None else self.max_speed[:, None, None]

        # Colliding pairs a < b with at least one movable end, and who gets +f / -f.
        a, b = np.triu_indices(E, k=1)
        keep = self.collide[a] & self.collide[b] & (self.movable[a] | self.movable[b])
        self._pair_a, self._pair_b = a[keep], b[keep]
        n_pairs = len(self._pair_a)
        self._signs = np.zeros((N, n_pairs))                              # (N, pairs)
        self._signs[self._pair_a[self._pair_a < N], np.flatnonzero(self._pair_a < N)] = 1.0
        self._signs[self._pair_b[self._pair_b < N], np.flatnonzero(self._pair_b < N)] = -1.0
        self._dmin = (self.size[self._pair_a] + self.size[self._pair_b])[:, None]   # (P, 1)
        self._geometry = None      # pair_geometry of the current state, once computed

        # Observation layout: (plus_row, minus_row) per 2-vector, all agents in world order.
        plus, minus, dims = [], [], []
        for i in range(N):
            rows = self._obs_rows(i)
            plus += [p for p, _ in rows]
            minus += [m for _, m in rows]
            dims.append(2 * len(rows))
        self._obs_plus, self._obs_minus = np.array(plus), np.array(minus)
        self.observation_dims = dict(zip(self.agents, dims))
        self.obs_slices = obs_slices(self.name)
        self.obs_total = sum(dims)

    # Rows of the state table, for _obs_rows.
    def _row_pos(self, e): return e
    def _row_vel(self, e): return self.n_entities + e
    @property
    def _row_goal(self): return 2 * self.n_entities
    @property
    def _row_zero(self): return 2 * self.n_entities + 1

    # ---- readable state: (B, E, 2) views of the world-last table
    @staticmethod
    def _readonly(x):
        x = x.view()
        x.flags.writeable = False
        return x

    @property
    def p_pos(self):
        """Positions (B, E, 2), world order, read-only."""
        return self._readonly(self._pos.transpose(2, 0, 1))

    @property
    def p_vel(self):
        """Velocities (B, E, 2), world order, read-only."""
        return self._readonly(self._vel.transpose(2, 0, 1))

    @property
    def goal(self):
        """Goal landmark index (B,) (simple_adversary; 0 elsewhere), read-only."""
        return self._readonly(self._goal)

    def _set_goal(self, goal):
        self._goal[:] = goal
        # Landmarks never move, so the goal row is set once per episode.
        self._goal_pos[:] = self._pos[self.n_agents + self._goal, :, np.arange(self.num_envs)].T

    # ---- scenario hooks
    def _obs_rows(self, i):
        """[(plus_row, minus_row), ...]: agent i's observation, one 2-vector per pair."""
        raise NotImplementedError

    def _reset_state(self):
        """Draw positions (and goal) for every world from self.rng."""
        raise NotImplementedError

    def _rewards(self):
        """Rewards (B, n_agents) float64 of the current state."""
        raise NotImplementedError

    # ---- array interface
    def observe_joint(self):
        """Every agent's observation of the current state, concatenated in world order.

        Returns (B, obs_total) float32. It is the transpose of a world-last
        (obs_total, B) array (column-major in memory): indexing is as usual, and
        it spares a costly transposing copy every step.
        """
        table = self._table
        obs = (table[self._obs_plus] - table[self._obs_minus]).reshape(self.obs_total, self.num_envs)
        return obs.astype(np.float32).T                                  # (B, obs_total)

    def _pair_geometry(self):
        """pair_geometry of the colliding pairs in the current state. It is computed once
        per step, after integration: it gives this step's rewards (simple_tag's touches)
        and the next step's contact forces."""
        if self._geometry is None:
            self._geometry = pair_geometry(self._pos, self._pair_a, self._pair_b)
        return self._geometry

    def reset_joint(self, seed=None):
        """New episode in every world; returns observe_joint(). seed=None continues the current generator."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._vel[:] = 0.0
        self._reset_state()
        self._geometry = None
        self.t = 0
        return self.observe_joint()

    def step_joint(self, actions):
        """actions (B, n_agents) int in world order -> (obs (B, obs_total) float32,
        rewards (B, n_agents) float64, truncated (B,) bool)."""
        actions = _check_actions(actions, (self.num_envs, self.n_agents), "actions")
        return self._step(actions)

    def _step(self, actions):
        if self.t >= self.max_steps:
            raise RuntimeError(f"episode over after max_steps={self.max_steps} steps; call reset()")
        N = self.n_agents
        ids = actions.T + self._action_offset                             # (N, B) rows of _fx/_fy
        force = np.empty((N, 2, self.num_envs))                           # (N, 2, B) on the agents
        force[:, 0] = self._fx.take(ids)
        force[:, 1] = self._fy.take(ids)
        if len(self._pair_a):
            force += contact_forces(*self._pair_geometry(), self._dmin, self._signs)
        integrate(self._pos[:N], self._vel[:N], force, self._max_speed, self.physics)  # landmarks stay
        self._geometry = None                                             # positions changed
        self.t += 1
        truncated = np.full(self.num_envs, self.t >= self.max_steps)
        return self.observe_joint(), self._rewards(), truncated

    # ---- PettingZoo-parallel-style dict interface
    def split(self, joint):
        """(B, obs_total) -> {agent: (B, obs_dim)} (views)."""
        return {a: joint[:, s] for a, s in self.obs_slices.items()}

    def reset(self, seed=None):
        """-> (obs {agent: (B, obs_dim) float32}, infos)."""
        obs = self.split(self.reset_joint(seed))
        return obs, {a: {} for a in self.agents}

    def step(self, actions):
        """actions {agent: (B,) int} -> (obs, rewards, terminations, truncations, infos), dicts by agent."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions: expected a dict {{agent name: (B,) int array}}, got {type(actions).__name__}")
        if actions.keys() != set(self.agents):
            missing = [a for a in self.agents if a not in actions]
            unknown = [a for a in actions if a not in self.agents]
            raise ValueError(f"actions: keys must be exactly {list(self.agents)}; "
                             f"missing {missing}, unknown {unknown}")
        shape = (self.num_envs,)
        joint = np.array([_check_actions(actions[a], shape, f"actions[{a!r}]", check_range=False)
                          for a in self.agents]).T                        # (B, N)
        try:
            _check_actions(joint, joint.shape, "actions")
        except ValueError:                                                # name the culprit
            for i, a in enumerate(self.agents):
                _check_actions(joint[:, i], shape, f"actions[{a!r}]")
        obs, rew, trunc = self._step(joint)
        no = np.zeros(self.num_envs, dtype=bool)
        return (self.split(obs), {a: rew[:, i] for i, a in enumerate(self.agents)},
                {a: no.copy() for a in self.agents}, {a: trunc.copy() for a in self.agents},
                {a: {} for a in self.agents})

    def set_state(self, p_pos, p_vel=None, goal=None):
        """Put every world in a given state; returns the observation dict and restarts the episode clock.

        p_pos, p_vel (B, E, 2) in world order (landmarks included; landmark
        velocities must be 0). goal (B,) landmark index (simple_adversary only);
        None keeps the current goal.
        """
        shape = (self.num_envs, self.n_entities, 2)
        p_pos = _check_state(p_pos, shape, "p_pos")
        p_vel = np.zeros(shape) if p_vel is None else _check_state(p_vel, shape, "p_vel")
        if np.any(p_vel[:, ~self.movable] != 0):
            raise ValueError("p_vel: landmarks are fixed; their velocity must be 0")
        if goal is not None:
            if self.name != "simple_adversary":
                raise ValueError(f"goal: {self.name} has no goal; pass goal=None")
            goal = np.asarray(goal)
            if goal.dtype.kind not in "iu" or goal.shape != (self.num_envs,):
                raise ValueError(f"goal: expected integer landmark indices of shape ({self.num_envs},), "
                                 f"got dtype {goal.dtype}, shape {goal.shape}")
            if np.any((goal < 0) | (goal >= self.n_landmarks)):
                raise ValueError(f"goal: landmark indices must be in {{0, 1}}, got {np.unique(goal)}")
        self._pos[:] = p_pos.transpose(1, 2, 0)
        self._vel[:] = p_vel.transpose(1, 2, 0)
        self._set_goal(self._goal if goal is None else goal)
        self._geometry = None
        self.t = 0
        return self.split(self.observe_joint())


class SimpleAdversary(ParticleEnv):
    """Two good agents know which of two landmarks is the goal; the adversary does not.
    Good agents are rewarded for being near the goal and for the adversary being far
    from it; the adversary for being near it. Nothing collides."""
    name = "simple_adversary"
    agents = ("adversary_0", "agent_0", "agent_1")
    n_adversaries = 1
    n_landmarks = 2
    size = np.array([0.15, 0.15, 0.15, 0.08, 0.08])
    accel = np.full(3, DEFAULT_ACCEL)
    max_speed = None
    collide = np.zeros(5, dtype=bool)

    def _obs_rows(self, i):
        lms = [(self._row_pos(self.n_agents + l), i) for l in range(self.n_landmarks)]
        others = [(j, i) for j in range(self.n_agents) if j != i]
        if i < self.n_adversaries:
            return lms + others                                  # [lm0, lm1, others] - self      (8)
        return [(self._row_goal, i)] + lms + others              # [goal, lm0, lm1, others] - self (10)

    def _reset_state(self):
        B = self.num_envs
        self._pos[:] = self.rng.uniform(-1.0, 1.0, (B, self.n_entities, 2)).transpose(1, 2, 0)
        self._set_goal(self.rng.integers(0, self.n_landmarks, B))

    def _rewards(self):
        A, N = self.n_adversaries, self.n_agents
        d = self._pos[:N] - self._goal_pos                                 # (N, 2, B)
        dist = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)                        # (N, B) distance to the goal
        rew = np.empty((N, self.num_envs))
        rew[:A] = -dist[:A]
        rew[A:] = -dist[A:].min(0) + dist[:A].sum(0)                      # the same for every good agent
        return rew.T.copy()                                                # (B, N)


class SimpleTag(ParticleEnv):
    """Three slower adversaries chase one faster good agent among two obstacles.
    Every touch costs the good agent 10 and pays every adversary 10; the good
    agent is also penalised for leaving the arena. Everything collides."""
    name = "simple_tag"
    agents = ("adversary_0", "adversary_1", "adversary_2", "agent_0")
    n_adversaries = 3
    n_landmarks = 2
    size = np.array([0.075, 0.075, 0.075, 0.05, 0.2, 0.2])
    accel = np.array([3.0, 3.0, 3.0, 4.0])
    max_speed = np.array([1.0, 1.0, 1.0, 1.3])
    collide = np.ones(6, dtype=bool)

    def __init__(self, num_envs=1, max_steps=25, physics=DEFAULT_PHYSICS):
        super().__init__(num_envs, max_steps, physics)
        A, N = self.n_adversaries, self.n_agents
        # _touch_pairs[g, a]: index in the pair list of (adversary a, good agent A + g).
        index = {(a, b): p for p, (a, b) in enumerate(zip(self._pair_a, self._pair_b))}
        self._touch_pairs = np.array([[index[a, g] for a in range(A)] for g in range(A, N)])
        self._touch_dmin = self._dmin[self._touch_pairs]                  # (G, A, 1)

    def _obs_rows(self, i):
        zero = self._row_zero
        rows = [(self._row_vel(i), zero), (self._row_pos(i), zero)]        # own velocity, position
        rows += [(self._row_pos(self.n_agents + l), i) for l in range(self.n_landmarks)]
        rows += [(j, i) for j in range(self.n_agents) if j != i]           # other agents - self
        rows += [(self._row_vel(j), zero) for j in range(self.n_adversaries, self.n_agents) if j != i]
        return rows

    def _reset_state(self):
        B, N = self.num_envs, self.n_agents
        self._pos[:N] = self.rng.uniform(-1.0, 1.0, (B, N, 2)).transpose(1, 2, 0)
        self._pos[N:] = self.rng.uniform(-0.9, 0.9, (B, self.n_landmarks, 2)).transpose(1, 2, 0)

    def _rewards(self):
        A, N = self.n_adversaries, self.n_agents
        _, dist = self._pair_geometry()                                    # (P, B), pairs (a, b), a < b
        touching = dist[self._touch_pairs] < self._touch_dmin              # (G, A, B) good/adversary pairs
        touch = touching.sum(1)                                            # (G, B) adversaries on each good agent
        bound = boundary_penalty(np.abs(self._pos[A:N]))                   # (G, 2, B)
        rew = np.empty((N, self.num_envs))
        rew[A:] = -10.0 * touch - bound[:, 0] - bound[:, 1]
        rew[:A] = 10.0 * touch.sum(0)                                      # every touching pair, for every adversary
        return rew.T.copy()                                                # (B, N)


SCENARIOS = {"simple_adversary": SimpleAdversary, "simple_tag": SimpleTag}


def make(name, num_envs=1, max_steps=25, physics=DEFAULT_PHYSICS):
    """A batch of num_envs worlds of scenario ``name`` ("simple_adversary" | "simple_tag")
    in the physics world ``physics`` ("paper" | "mpe2")."""
    if name not in SCENARIOS:
        raise ValueError(f"name: unknown environment {name!r}; expected one of {list(SCENARIOS)}")
    return SCENARIOS[name](num_envs=num_envs, max_steps=max_steps, physics=physics)


def obs_slices(scenario):
    """{agent: slice} of each agent's columns in the concatenated (world-order) observation."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: unknown environment {scenario!r}; expected one of {list(SCENARIOS)}")
    dims = {"simple_adversary": (8, 10, 10), "simple_tag": (16, 16, 16, 14)}[scenario]
    ends = np.cumsum(dims)
    return {a: slice(int(e - d), int(e)) for a, d, e in zip(SCENARIOS[scenario].agents, dims, ends)}


def learner_obs(joint_obs, scenario="simple_adversary"):
    """agent_0's observation (columns 8:18 in simple_adversary) from (..., obs_total)."""
    return joint_obs[..., obs_slices(scenario)[LEARNER]]


# --------------------------------------------------------------------------
# Scripted experts (pure functions of the positions: the same in both physics worlds)
# --------------------------------------------------------------------------
def follow(delta):
    """The action that reduces the larger-magnitude axis of delta = target - self.  (..., 2) -> (...,)

    Ties go to x. Along x: right if dx > 0, left if dx < 0; along y: up if dy > 0,
    down otherwise. A delta of exactly (0, 0) (already there) gives "none" -- our
    stated choice; it has probability zero with continuous positions.
    """
    dx, dy = delta[..., 0], delta[..., 1]
    on_x = np.abs(dx) >= np.abs(dy)
    act_x = np.where(dx > 0, RIGHT, np.where(dx < 0, LEFT, NONE))
    act_y = np.where(dy > 0, UP, DOWN)
    return np.where(on_x, act_x, act_y).astype(np.int64)


def epsilon_random(actions, rng, eps=EPS):
    """Replace each action by a uniform random one (of the 5) with probability eps.
    Both draws are always made, so the generator advances the same way whatever eps is."""
    explore = rng.random(actions.shape) < eps
    random = rng.integers(0, N_ACTIONS, actions.shape)
    return np.where(explore, random, actions)


def cooperative_expert(p_pos, agent, landmark, rng, eps=EPS, n_agents=3):
    """Agent ``agent`` (entity index) heads for its assigned landmark (B,) index; eps-random.
    p_pos (B, E, 2) -> actions (B,)."""
    B = p_pos.shape[0]
    target = p_pos[np.arange(B), n_agents + np.asarray(landmark)]        # (B, 2)
    return epsilon_random(follow(target - p_pos[:, agent]), rng, eps)


def adversarial_expert(p_pos, rng, eps=EPS, adversary=0, n_adversaries=1, n_agents=3):
    """The adversary heads for the landmark nearest to any good agent (it guesses the
    goal is the landmark some good agent is closest to); eps-random. (B, E, 2) -> (B,)."""
    good = p_pos[:, n_adversaries:n_agents]                              # (B, G, 2)
    lms = p_pos[:, n_agents:]                                            # (B, L, 2)
    d = good[:, :, None] - lms[:, None]                                  # (B, G, L, 2)
    dist = np.einsum("bglc,bglc->bgl", d, d)                             # squared: same argmin
    nearest = dist.min(1).argmin(1)                                      # (B,) landmark index
    target = lms[np.arange(len(lms)), nearest]                           # (B, 2)
    return epsilon_random(follow(target - p_pos[:, adversary]), rng, eps)


# --------------------------------------------------------------------------
# The benchmark: simple_adversary from the learner's (agent_0's) point of view
# --------------------------------------------------------------------------
class Benchmark:
    """simple_adversary with 100-step episodes as a batched single-agent environment.

    The learner is agent_0 and is assigned the goal; agent_1 runs the cooperative
    expert towards the other landmark; the adversary runs the adversarial expert.
    The learner sees its 10-value observation and gets the good-agent reward.
    Episodes have a fixed length, so all worlds end together and are auto-reset.
    One generator (self.env.rng) drives resets and the experts' random actions.
    physics ("paper" | "mpe2") is the world's integration order (see integrate).
    """
    obs_dim = 10
    n_actions = N_ACTIONS

    def __init__(self, num_envs=1, max_steps=BENCH_STEPS, eps=EPS, physics=DEFAULT_PHYSICS):
        self.env = make("simple_adversary", num_envs=num_envs, max_steps=max_steps, physics=physics)
        self.num_envs, self.max_steps, self.eps = self.env.num_envs, max_steps, eps
        self.physics = self.env.physics
        self._learner = obs_slices("simple_adversary")[LEARNER]

    def reset(self, seed=None):
        """-> obs (B, 10) float32."""
        return self.env.reset_joint(seed)[:, self._learner]

    def step(self, action):
        """action (B,) int in 0..4 -> (obs (B, 10) float32, reward (B,) float64, done (B,) bool, info).

        info["joint_action"] (B, 3): the (adversary, agent_0, agent_1) actions applied;
        info["final_obs"] (B, 10) when done (the returned obs is then the new episode's first).
        """
        env = self.env
        action = _check_actions(action, (self.num_envs,), "action")
        adv = adversarial_expert(env.p_pos, env.rng, self.eps)
        other = cooperative_expert(env.p_pos, 2, 1 - env.goal, env.rng, self.eps)
        joint = np.stack([adv, action, other], axis=1)                   # (B, 3) world order
        obs, rew, done = env._step(joint)
        obs = obs[:, self._learner]
        info = {"joint_action": joint}
        if done[0]:
            info["final_obs"] = obs
            obs = self.reset()
        return obs, rew[:, 1].copy(), done, info


# Mean return +- 95% CI of scripted learners over 300 episodes, measured on MPE2 itself:
# they hold for physics="mpe2" (the paper's world has no measured reference).
REFERENCE_RETURNS = {"random": (12.1, 2.4), "still": (20.4, 3.3), "follow_goal": (41.6, 3.6)}


def scripted_policy(name, rng=None, eps=0.0):
    """A scripted learner for the benchmark: obs (B, 10) -> actions (B,).

    "random" (uniform), "still" (always none), "follow_goal" (follow(goal - self),
    obs[:, 0:2]); with eps > 0 a uniform random action with probability eps
    (follow_goal only; draws from rng).
    """
    rng = np.random.default_rng() if rng is None else rng
    if name == "random":
        return lambda obs: rng.integers(0, N_ACTIONS, len(obs))
    if name == "still":
        return lambda obs: np.zeros(len(obs), dtype=np.int64)
    if name == "follow_goal":
        if eps > 0:
            return lambda obs: epsilon_random(follow(obs[:, 0:2]), rng, eps)
        return lambda obs: follow(obs[:, 0:2])
    raise ValueError(f"name: unknown scripted policy {name!r}; expected one of {list(REFERENCE_RETURNS)}")


def evaluate(policy_fn, n_episodes=300, seed=0, max_steps=BENCH_STEPS, eps=EPS, physics=DEFAULT_PHYSICS,
             pass_bench=False):
    """Run n_episodes benchmark worlds in parallel for one episode; per-episode returns (n_episodes,).
    policy_fn maps the learner's observations (B, 10) to actions (B,); with pass_bench it is
    called as policy_fn(obs, bench), for a planner that reads the worlds' true state."""
    bench = Benchmark(num_envs=n_episodes, max_steps=max_steps, eps=eps, physics=physics)
    obs = bench.reset(seed)
    returns = np.zeros(n_episodes)
    for _ in range(max_steps):
        obs, reward, done, _ = bench.step(policy_fn(obs, bench) if pass_bench else policy_fn(obs))
        returns += reward
    return returns


def evaluate_scripted(name, n_episodes=300, seed=0, eps=0.0, physics=DEFAULT_PHYSICS):
    """evaluate() of a scripted learner; the learner's random draws use their own generator."""
    rng = np.random.default_rng([seed, 1])
    return evaluate(scripted_policy(name, rng, eps), n_episodes, seed, physics=physics)


def mean_ci(x):
    """(mean, half-width of the normal 95% confidence interval of the mean)."""
    x = np.asarray(x, dtype=np.float64)
    return float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x)))


# --------------------------------------------------------------------------
# Offline datasets
# --------------------------------------------------------------------------
def _dataset_actions(setting, scenario, env, rng):
    """The joint action (B, n_agents) of one dataset step."""
    B, N = env.num_envs, env.n_agents
    if setting == "random":
        return rng.integers(0, N_ACTIONS, (B, N))
    if scenario != "simple_adversary":
        raise ValueError(f"setting: {setting!r} is defined for simple_adversary only; {scenario} has 'random'")
    if setting == "spurious":
        a = rng.integers(0, N_ACTIONS, (B, N))                           # adversary, agent_0, agent_1
        copy = rng.random(B) < COPY_PROB
        a[:, 2] = np.where(copy, a[:, 1], a[:, 2])
        return a
    if setting == "expert":
        adv = adversarial_expert(env.p_pos, rng)
        a0 = cooperative_expert(env.p_pos, 1, env.goal, rng)
        a1 = cooperative_expert(env.p_pos, 2, 1 - env.goal, rng)
        return np.stack([adv, a0, a1], axis=1)
    raise ValueError(f"setting: unknown dataset setting {setting!r}; expected one of {list(DATASET_SETTINGS)}")


def make_dataset(setting, n_episodes=1000, n_steps=BENCH_STEPS, seed=0, scenario="simple_adversary",
                 physics=DEFAULT_PHYSICS):
    """Generate n_episodes episodes of n_steps steps, all episodes at once.

    Returns a dict, episode-major: obs / next_obs (E, T, obs_total) float32 (every
    agent's observation before / after each step, world order), actions (E, T, N)
    int8, rewards (E, T, N) float32, episode (E,) int32, goal (E,) int8 (-1 when
    the scenario has none), positions (E, T+1, entities, 2) float32 (for rendering),
    plus metadata: format_version, scenario, setting, seed, physics, agents, obs_dims.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: unknown environment {scenario!r}; expected one of {list(SCENARIOS)}")
    if setting not in DATASET_SETTINGS:
        raise ValueError(f"setting: unknown dataset setting {setting!r}; expected one of {list(DATASET_SETTINGS)}")
    env = make(scenario, num_envs=n_episodes, max_steps=n_steps, physics=physics)
    o = env.reset_joint(seed)
    rng = env.rng
    E, T, N, D = n_episodes, n_steps, env.n_agents, env.obs_total
    obs = np.empty((E, T, D), np.float32)
    next_obs = np.empty((E, T, D), np.float32)
    actions = np.empty((E, T, N), np.int8)
    rewards = np.empty((E, T, N), np.float32)
    positions = np.empty((E, T + 1, env.n_entities, 2), np.float32)
    positions[:, 0] = env.p_pos
    goal = env.goal.astype(np.int8) if scenario == "simple_adversary" else np.full(E, -1, np.int8)
    for t in range(T):
        a = _dataset_actions(setting, scenario, env, rng)
        obs[:, t] = o
        o, r, _ = env._step(a)
        next_obs[:, t], actions[:, t], rewards[:, t] = o, a, r
        positions[:, t + 1] = env.p_pos
    return {"obs": obs, "next_obs": next_obs, "actions": actions, "rewards": rewards,
            "episode": np.arange(E, dtype=np.int32), "goal": goal, "positions": positions,
            "format_version": DATASET_FORMAT_VERSION, "scenario": scenario, "setting": setting,
            "seed": int(seed), "physics": env.physics, "agents": tuple(env.agents),
            "obs_dims": tuple(env.observation_dims[a] for a in env.agents)}


_ARRAY_KEYS = {"obs": np.float32, "next_obs": np.float32, "actions": np.int8, "rewards": np.float32,
               "episode": np.int32, "goal": np.int8, "positions": np.float32}
_META_KEYS = ("format_version", "scenario", "setting", "seed", "physics", "agents", "obs_dims")


def save_dataset(path, data):
    """Write a dataset as .npz, atomically (temp file, then os.replace).

    The zip entries get a fixed timestamp, so the same data always gives the same bytes.
    """
    path = os.fspath(path)
    _check_dataset(data, path)
    arrays = {k: np.ascontiguousarray(data[k]) for k in _ARRAY_KEYS}
    arrays.update({k: np.asarray(data[k]) for k in _META_KEYS})
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as zf:
            for k, v in arrays.items():
                info = zipfile.ZipInfo(k + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                with zf.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, v, allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_dataset(path):
    """Read a dataset written by save_dataset; ValueError if it is unreadable, of another
    format version, or has missing keys or inconsistent shapes/dtypes."""
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except Exception as e:  # missing, truncated, bad CRC, not a zip, pickled objects...
        raise ValueError(f"{path}: not a readable dataset file ({type(e).__name__}: {e})") from None
    if "format_version" not in raw:
        raise ValueError(f"{path}: no format_version; not a dataset written by save_dataset")
    version = raw["format_version"]
    if version.shape != () or version.dtype.kind not in "iu" or int(version) != DATASET_FORMAT_VERSION:
        raise ValueError(f"{path}: dataset format version {version} is not the supported "
                         f"version {DATASET_FORMAT_VERSION} (which records the physics world that "
                         f"made the data); regenerate the dataset")
    missing = [k for k in (*_ARRAY_KEYS, *_META_KEYS) if k not in raw]
    if missing:
        raise ValueError(f"{path}: dataset lacks keys {missing}")
    data = {k: raw[k] for k in _ARRAY_KEYS}
    data.update(format_version=int(version), scenario=str(raw["scenario"]), setting=str(raw["setting"]),
                seed=int(raw["seed"]), physics=str(raw["physics"]),
                agents=tuple(str(a) for a in raw["agents"]), obs_dims=tuple(int(d) for d in raw["obs_dims"]))
    _check_dataset(data, path)
    return data


def _check_dataset(data, where):
    """Shapes, dtypes and metadata consistent with the scenario; ValueError otherwise."""
    def bad(msg):
        raise ValueError(f"{where}: inconsistent dataset: {msg}")
    scenario = data.get("scenario")
    if scenario not in SCENARIOS:
        bad(f"unknown scenario {scenario!r}")
    if data.get("physics") not in PHYSICS:
        bad(f"physics {data.get('physics')!r} is not one of {PHYSICS}")
    cls = SCENARIOS[scenario]
    N, D = len(cls.agents), sum(obs_slices(scenario)[a].stop - obs_slices(scenario)[a].start for a in cls.agents)
    E_ent = N + cls.n_landmarks
    if tuple(data["agents"]) != cls.agents:
        bad(f"agents {data['agents']} are not {cls.agents}")
    for k, dtype in _ARRAY_KEYS.items():
        if np.asarray(data[k]).dtype != dtype:
            bad(f"{k} has dtype {np.asarray(data[k]).dtype}, expected {np.dtype(dtype)}")
    if data["obs"].ndim != 3:
        bad(f"obs has shape {data['obs'].shape}, expected (episodes, steps, {D})")
    E, T = data["obs"].shape[:2]
    expected = {"obs": (E, T, D), "next_obs": (E, T, D), "actions": (E, T, N), "rewards": (E, T, N),
                "episode": (E,), "goal": (E,), "positions": (E, T + 1, E_ent, 2)}
    for k, shape in expected.items():
        if data[k].shape != shape:
            bad(f"{k} has shape {data[k].shape}, expected {shape}")
    if data["actions"].size and (data["actions"].min() < 0 or data["actions"].max() >= N_ACTIONS):
        bad(f"actions outside 0..{N_ACTIONS - 1}")


def load_or_make_dataset(path, setting, n_episodes=1000, n_steps=BENCH_STEPS, seed=0,
                         scenario="simple_adversary", physics=DEFAULT_PHYSICS):
    """Load the dataset at path if it is valid and was made with these arguments (the same
    physics world included); else make and save it."""
    check_physics(physics)
    if os.path.exists(path):
        try:
            data = load_dataset(path)
            wanted = {"setting": setting, "seed": int(seed), "scenario": scenario, "physics": physics,
                      "size": (n_episodes, n_steps)}
            found = {"setting": data["setting"], "seed": data["seed"], "scenario": data["scenario"],
                     "physics": data["physics"], "size": data["obs"].shape[:2]}
            differ = [f"{k} {found[k]!r}, not {wanted[k]!r}" for k in wanted if found[k] != wanted[k]]
            if not differ:
                return data
            warnings.warn(f"{path}: made with other arguments ({'; '.join(differ)}); regenerating")
        except ValueError as e:
            warnings.warn(f"{e}; regenerating")
    data = make_dataset(setting, n_episodes, n_steps, seed, scenario, physics)
    save_dataset(path, data)
    return data


# --------------------------------------------------------------------------
# Rendering (matplotlib imported lazily: it is slow to import and only needed here)
# --------------------------------------------------------------------------
GOOD_COLOR = (0.35, 0.35, 0.85)      # MPE's colours
ADVERSARY_COLOR = (0.85, 0.35, 0.35)
LANDMARK_COLOR = (0.15, 0.15, 0.15)
GOAL_COLOR = (0.15, 0.65, 0.15)


def render_world(ax, p_pos, goal=None, scenario="simple_adversary", lim=1.5, title=None):
    """Draw one world: p_pos (E, 2) in world order, goal landmark index or None."""
    from matplotlib.patches import Circle
    cls = SCENARIOS[scenario]
    p_pos = np.asarray(p_pos)
    N = len(cls.agents)
    for e, (x, y) in enumerate(p_pos):
        if e < cls.n_adversaries:
            color = ADVERSARY_COLOR
        elif e < N:
            color = GOOD_COLOR
        else:
            color = GOAL_COLOR if goal is not None and e - N == goal else LANDMARK_COLOR
        ax.add_patch(Circle((x, y), cls.size[e], color=color, alpha=0.9, zorder=2 if e < N else 1))
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title)


def save_episode_gif(path, positions, goal=None, scenario="simple_adversary", fps=10, lim=1.5, size=3.0,
                     physics=None):
    """Write an episode, positions (T, E, 2), as an animated GIF (matplotlib + Pillow, no display).
    physics ("paper" | "mpe2" | None): when given, each frame's title names the world."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    positions = np.asarray(positions)
    world = scenario if physics is None else f"{scenario} ({check_physics(physics)} physics)"
    fig = Figure(figsize=(size, size))
    FigureCanvasAgg(fig)                 # off-screen canvas: no pyplot, no display needed
    ax = fig.add_subplot(1, 1, 1)

    def draw(t):
        ax.clear()
        render_world(ax, positions[t], goal, scenario, lim, title=f"{world} t={t}")
        return []

    anim = FuncAnimation(fig, draw, frames=len(positions), blit=False)
    anim.save(os.fspath(path), writer=PillowWriter(fps=fps))
