"""planner.py -- the SMAWM that plans: the paper's model with three options on top (the planning and
imagination studies use it; the paper's model stays in smawm.py).

    the Markov input   the encoder reads x_t = [o_t, o_t - o_{t-1}, code(a_{t-1})], which holds the velocity
                       o_t lacks (in MPE2's world o_{t+1} = o_t + dt v_t does not depend on a_t)
    one-hot actions    each agent's action enters f_node as 5 values, not one number
    the k-step loss    open loop from s_t with the recorded actions, on windows of k steps of one episode:
                       loss = MSE(o_t, dec(s_t)) + (1/k) sum_{j=1..k} MSE(o_{t+j}, dec(s_{t+j}))   (k = 1: the paper's)
"""
from dataclasses import dataclass

import numpy as np

import smawm
from smawm import _check, _check_actions, _check_obs, mse_loss


def previous_step(obs, actions):
    """Episode-major o_t (E, T, d), joint a_t (E, T, K) -> o_{t-1}, a_{t-1} (at t = 0: o_0 and "none" for all)."""
    return (np.concatenate([obs[:, :1], obs[:, :-1]], axis=1),
            np.concatenate([np.zeros_like(actions[:, :1]), actions[:, :-1]], axis=1))


@dataclass(frozen=True)
class PlannerConfig(smawm.SMAWMConfig):
    """SMAWMConfig with the options: action_encoding "index" (the paper's) or "onehot"; state_input "frame"
    (o_t alone, the paper's) or "markov"; rollout_steps k of the k-step loss (1: the paper's)."""
    action_encoding: str = "onehot"
    state_input: str = "markov"
    rollout_steps: int = 10

    def __post_init__(self):
        super().__post_init__()
        _check(self.action_encoding in ("index", "onehot"), "PlannerConfig.action_encoding",
               f"must be 'index' or 'onehot', got {self.action_encoding!r}")
        _check(self.state_input in ("frame", "markov"), "PlannerConfig.state_input",
               f"must be 'frame' or 'markov', got {self.state_input!r}")
        _check(smawm._ints([self.rollout_steps]), "PlannerConfig.rollout_steps",
               f"must be a positive int, got {self.rollout_steps!r}")

    @property
    def action_dim(self):
        return 1 if self.action_encoding == "index" else self.n_actions

    @property
    def input_dim(self):
        """The encoder's input: obs_dim ("frame"), or 2 obs_dim + K A ("markov")."""
        return self.obs_dim if self.state_input == "frame" else 2 * self.obs_dim + self.n_agents * self.action_dim


def action_code(a, cfg, dtype):
    """Action ids (...) -> (..., A): the index code of smawm.action_code, or one-hot."""
    if cfg.action_encoding == "index":
        return smawm.action_code(a, cfg.n_actions, dtype)
    return np.eye(cfg.n_actions, dtype=dtype)[a]


def markov_inputs(obs, actions, cfg, dtype):
    """Episode-major o_t (E, T, obs_dim), joint a_t (E, T, K) ids -> x_t = [o_t, o_t - o_{t-1}, code(a_{t-1})]
    (E, T, input_dim), from previous_step."""
    obs = np.asarray(obs, dtype=dtype)
    prev_obs, prev_actions = previous_step(obs, np.asarray(actions, np.int64))
    code = action_code(prev_actions, cfg, dtype)                                     # (E, T, K, A)
    return np.concatenate([obs, obs - prev_obs, code.reshape(*obs.shape[:2], -1)], axis=-1)


def episode_windows(obs, actions, next_obs, k):
    """Episode-major (E, T, .) arrays -> the windows of k steps that start at t = 0, k, 2k, .. (n = T // k
    per episode): obs o_t (E*n, d), actions (E*n, k, K), next_obs o_{t+1} .. o_{t+k} (E*n, k, d)"""
    E, T = obs.shape[:2]
    n = T // k
    # the windows do not overlap: an epoch steps through each transition once, as with k = 1
    return (obs[:, :n * k:k].reshape(E * n, -1), actions[:, :n * k].reshape(E * n, k, -1),
            next_obs[:, :n * k].reshape(E * n, k, -1))


class PlannerSMAWM(smawm.SMAWM):
    """SMAWM with PlannerConfig's options. encode, predict and loss also take prev_obs o_{t-1} (B, obs_dim)
    and prev_actions a_{t-1} (B, K) when the input is "markov" (None, None: an episode's first step)."""
    KIND = "planner_smawm"
    CONFIG = PlannerConfig

    @property
    def reads_history(self):
        return self.cfg.state_input == "markov"

    def _summary(self):
        cfg = self.cfg
        return (f"{super()._summary()}, actions {cfg.action_encoding}, input {cfg.state_input} "
                f"({cfg.input_dim}), {cfg.rollout_steps}-step loss")

    def _action_columns(self, actions):
        return action_code(actions, self.cfg, self.P.dtype).transpose(2, 1, 0)      # (A, K, B)

    def _encoder_input(self, obs, name="obs", prev_obs=None, prev_actions=None):
        """The checked encoder input (B, input_dim): o_t itself ("frame"), or x_t of markov_inputs."""
        cfg, dtype = self.cfg, self.P.dtype
        obs = _check_obs(obs, name, cfg.obs_dim, dtype)
        if cfg.state_input == "frame":
            _check(prev_obs is None and prev_actions is None, "prev_obs, prev_actions",
                   "a 'frame' model reads o_t alone (state_input='markov' reads the history)")
            return obs
        _check((prev_obs is None) == (prev_actions is None), "prev_obs, prev_actions",
               "give both, or neither for the first step of an episode")
        if prev_obs is None:                                         # a first step: o_{-1} = o_0, "none"
            prev_obs, prev_actions = obs, np.zeros((len(obs), cfg.n_agents), np.int64)
        prev_obs = _check_obs(prev_obs, "prev_obs", cfg.obs_dim, dtype, batch=len(obs))
        prev_actions = _check_actions(prev_actions, "prev_actions", (len(obs), cfg.n_agents), cfg.n_actions)
        code = action_code(prev_actions, cfg, dtype).reshape(len(obs), -1)          # (B, K A)
        return np.concatenate([obs, obs - prev_obs, code], axis=-1)

    def encode(self, obs, prev_obs=None, prev_actions=None):
        return self.enc.forward(self.P, self._encoder_input(obs, "obs", prev_obs, prev_actions).T)[0].T

    def predict(self, obs0, actions, prev_obs=None, prev_actions=None):
        return self._rollout(self._encoder_input(obs0, "obs0", prev_obs, prev_actions), actions)

    def loss(self, obs, actions, next_obs, prev_obs=None, prev_actions=None):
        """The k-step loss of windows: obs o_t (B, obs_dim), actions a_t .. a_{t+k-1} (B, k, K), next_obs
        o_{t+1} .. o_{t+k} (B, k, obs_dim) -> (loss, P.grad); `self.terms` the parts."""
        x = self._encoder_input(obs, "obs", prev_obs, prev_actions)                 # (B, input_dim)
        actions, next_obs = self._check_actions(actions, len(x), rollout=True), np.asarray(next_obs)
        B, k, _ = actions.shape
        _check(k >= 1, "actions", f"expected at least one step, got shape {actions.shape}")
        _check(next_obs.shape == (B, k, self.cfg.obs_dim), "next_obs",
               f"expected shape ({B}, {k}, {self.cfg.obs_dim}), got {next_obs.shape}")
        next_obs = _check_obs(next_obs.reshape(B * k, -1), "next_obs", self.cfg.obs_dim, self.P.dtype)
        total, recon, pred = self._loss(*self._window_columns(x, actions, next_obs.reshape(B, k, -1)))
        self.terms = {"recon": recon, "pred": pred}
        return total, self.P.grad

    def _window_columns(self, x, actions, next_obs):
        """Windows batch-first -> columns: x (input_dim, B), actions encoded (k, A, K, B), next_obs (k, obs_dim, B)"""
        code = action_code(actions, self.cfg, self.P.dtype)                          # (B, k, K, A)
        return x.T, code.transpose(1, 3, 2, 0), next_obs.transpose(1, 2, 0)

    def batches(self, data, val_fraction, rng):
        """Windows of rollout_steps transitions of one episode, split by episode: (train, val or None)."""
        cfg, k = self.cfg, self.cfg.rollout_steps
        obs, actions, next_obs = smawm.dataset_arrays(data, cfg.obs_dim)
        _check(obs.ndim == 3, "data", f"expected episode-major arrays (E, T, .), got obs {obs.shape}")
        E, T = obs.shape[:2]
        _check(k <= T, "PlannerConfig.rollout_steps", f"{k} steps are longer than an episode ({T} steps)")
        _check_obs(obs.reshape(-1, cfg.obs_dim), "data obs", cfg.obs_dim, np.float32)
        _check_obs(next_obs.reshape(-1, cfg.obs_dim), "data next_obs", cfg.obs_dim, np.float32)
        _check_actions(actions, "data actions", (E, T, cfg.n_agents), cfg.n_actions)
        train_ep, val_ep = smawm.split_episodes(E, val_fraction, rng)
        if cfg.state_input == "markov":
            obs = markov_inputs(obs, actions, cfg, np.float32)                      # x_t (E, T, input_dim)

        def make(ep):
            x, a, nxt = episode_windows(obs[ep], actions[ep], next_obs[ep], k)
            return smawm.Batches(*self._window_columns(x, a, nxt), self.P.dtype)
        return make(train_ep), (make(val_ep) if len(val_ep) else None)

    def _forward(self, obs, a, next_obs):
        """The k-step loss on columns: obs (input_dim, B), a (k, A, K, B), next_obs (k, obs_dim, B): encode
        once, s_{t+j} = s_{t+j-1} + T(s_{t+j-1}, a_{t+j-1}) open loop. -> recon, pred, cache"""
        k = len(a)
        s, c_enc = self.enc.forward(self.P, obs)                     # s_t (K*D, B)
        o_hat, c_dec = self.dec.forward(self.P, s)                   # (obs_dim, B)
        recon, d_o_hat = mse_loss(o_hat, obs[:self.cfg.obs_dim])     # MSE(o_t, dec(s_t))
        cache = {"enc": c_enc, "dec": c_dec, "d_o_hat": d_o_hat, "steps": []}
        pred, s_next = 0.0, s
        for j in range(k):                                           # open loop: the recorded a_{t+j}
            s_next, c_tr = self._step(s_next, a[j])                  # s_{t+j+1} (K*D, B)
            o_next_hat, c_dec_next = self.dec.forward(self.P, s_next)            # (obs_dim, B)
            mse, d_o_next_hat = mse_loss(o_next_hat, next_obs[j])    # MSE(o_{t+j+1}, dec(s_{t+j+1}))
            pred += mse / k
            # the transition that made s_{t+j+1}, its decoder pass and d loss / d dec(s_{t+j+1})
            cache["steps"].append((c_tr, c_dec_next, d_o_next_hat / k))
        return recon, pred, cache

    def _backward(self, cache):
        """Back through time: add the loss's gradient into P.grad."""
        ds_later = None                  # d loss / d s_{t+j} through the later states (K*D, B)
        for c_tr, c_dec_next, d_o_next_hat in reversed(cache["steps"]):          # j = k, .., 1
            ds_next = self.dec.backward(self.P, d_o_next_hat, c_dec_next)        # via dec(s_{t+j})
            if ds_later is not None:
                ds_next += ds_later                                  # the whole d loss / d s_{t+j}
            # s_{t+j} = s_{t+j-1} + T(s_{t+j-1}, a_{t+j-1}): to s_{t+j-1} directly and through T
            ds_later = ds_next + self._flat(self._transition_backward(self._nodes(ds_next), c_tr))
        ds = self.dec.backward(self.P, cache["d_o_hat"], cache["dec"])           # (K*D, B)
        ds += ds_later                   # s_t reaches the loss decoded and through s_{t+1}
        self.enc.backward(self.P, ds, cache["enc"])


def train(data, cfg=PlannerConfig(), tcfg=smawm.TrainConfig(), seed=None, verbose=False, run_name="planner"):
    """Train one PlannerSMAWM through smawm.fit, initialized with seed (default tcfg.seed) -> (model, history)"""
    model = PlannerSMAWM(cfg, seed=tcfg.seed if seed is None else seed)
    return smawm.fit(model, data, tcfg, verbose, run_name)


def train_run(c, data, rid):
    """The PlannerSMAWM of a study's run config -> (model, history)"""
    return train(data, PlannerConfig(**c["smawm"]), smawm.TrainConfig(**c["train"]), run_name=rid)
