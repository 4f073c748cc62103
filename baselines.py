"""baselines.py -- the World Model baseline (WM) of Ha & Schmidhuber, by hand on the kit in smawm.py.

1. VAE: o_t (10) -> q(z | o) = N(mu, exp(logvar)), z (5) = mu + std * eps decoded back to o_t;
   loss MSE(o, dec(z)) + beta * KL(q(z | o) || N(0, I)).
2. MDRNN on the frozen z_t = mu(o_t): an LSTM (10) reads [z_t, a_t], a linear head turns h_{t+1} into a
   3-Gaussian mixture over z_{t+1}; loss MSE(sum_k pi_k mu_k, z_{t+1}) (the paper's), by truncated BPTT.
The agent's features: [z_t, h_t] (15; 25 for wm_configs(15)). Float32 training, float64 gradient checks."""
from collections import namedtuple
from dataclasses import asdict, dataclass, replace

import numpy as np

from envs import _check, learner_obs     # _check: a ValueError "arg: msg" unless ok
from smawm import (MLP, N_ACTIONS, Params, TrainConfig, action_code, fit_loop, linear_backward,
                   linear_forward, load_params, log_softmax, merge_shapes, mse_loss, save_params,
                   split_episodes, tanh_backward, tanh_forward, torch_uniform)

OBS_DIM = 10                 # the learner's observation
JOINT_OBS_DIM = 28           # a dataset's observation: adversary_0 (8) | agent_0 (10) | agent_1 (10)
N_AGENTS = 3                 # joint action: adversary_0, agent_0, agent_1 (world order)
VAE_BETA = 0.01              # beta = 1 collapses the latent (docs/choices.md)
ACTIVE_VAR = 0.01            # a latent dim is "active" when Var_o[mu_d(o)] exceeds this (Burda et al.)
PAPER_WM_PARAMS, PAPER_SMAWM_PARAMS = 2434, 1590
ENCODER, DECODER, LSTM, HEAD = "vae.enc", "vae.dec", "mdrnn.lstm", "mdrnn.head"
STREAM_VAE, STREAM_MDRNN, STREAM_VAL = 1, 2, 3   # independent random streams per seed
VAE_TRAIN = TrainConfig(epochs=6, batch_size=512, lr=3e-3, lr_final=9e-4, keep_best=False)
MDRNN_TRAIN = TrainConfig(epochs=9, batch_size=64, lr=2e-2, lr_final=2e-3, max_grad_norm=1.0, keep_best=False)


@dataclass(frozen=True)
class VAEConfig:
    obs_dim: int = OBS_DIM
    latent_dim: int = 5
    hidden: tuple = (10, 10)          # hidden layers of the encoder and of the decoder (as in SMAWM)
    beta: float = VAE_BETA            # weight of the KL (summed over latent dims, mean over batch)

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(self.hidden))    # also when given a list
        _check(min(self.obs_dim, self.latent_dim, *self.hidden) >= 1, "VAEConfig",
               f"sizes must be positive, got {self}")
        _check(self.beta >= 0, "VAEConfig", f"beta must be >= 0, got {self.beta}")


@dataclass(frozen=True)
class MDRNNConfig:
    latent_dim: int = 5
    hidden: int = 10                  # the LSTM's h and c
    n_components: int = 3             # Gaussians in the mixture
    n_agents: int = N_AGENTS
    n_actions: int = N_ACTIONS
    window: int = 10                  # truncated-BPTT window (10 tiles a 100-step episode)
    residual: bool = True             # mixture means = z_t + head output: the head predicts the change of z

    def __post_init__(self):
        sizes = (self.latent_dim, self.hidden, self.n_components, self.n_agents, self.n_actions, self.window)
        _check(min(sizes) >= 1, "MDRNNConfig", f"sizes and window must be positive, got {self}")

    @property
    def input_dim(self):                  # [z_t, a_t]: each agent's action id as one number, as SMAWM's
        return self.latent_dim + self.n_agents


def wm_configs(latent_dim=5):
    """(VAEConfig, MDRNNConfig) of a WM whose z has latent_dim values; wm_configs(15) is `wm_z15`."""
    return VAEConfig(latent_dim=latent_dim), MDRNNConfig(latent_dim=latent_dim)


def check_latent_dims(vae_cfg, mdrnn_cfg):
    """The MDRNN models the VAE's latent: both configs must give it the same size."""
    _check(isinstance(vae_cfg, VAEConfig) and isinstance(mdrnn_cfg, MDRNNConfig), "vae_cfg, mdrnn_cfg",
           f"expected a VAEConfig and an MDRNNConfig, got {type(vae_cfg).__name__} and "
           f"{type(mdrnn_cfg).__name__}")
    _check(vae_cfg.latent_dim == mdrnn_cfg.latent_dim, "latent_dim",
           f"mdrnn_cfg.latent_dim = {mdrnn_cfg.latent_dim} differs from vae_cfg.latent_dim = "
           f"{vae_cfg.latent_dim}: the MDRNN models the VAE's latent (see wm_configs)")


def _array(x, arg, ndim, last=None, first=None, ints=False):
    """x as an array of ndim axes (first and last of the sizes given): finite reals, or (ints) action ids."""
    x = np.asarray(x)
    ok = x.ndim == ndim and (last is None or x.shape[-1] == last) and (first is None or x.shape[0] == first)
    _check(ok, arg, lambda: f"expected a {ndim}-d array ({first or 'any'} rows, last axis {last or 'any'}), "
           f"got shape {x.shape}")
    if ints:
        _check(np.issubdtype(x.dtype, np.integer), arg, lambda: f"expected integer action ids, got dtype {x.dtype}")
        _check(x.min(initial=0) >= 0 and x.max(initial=0) < N_ACTIONS, arg, f"action ids must be in 0..{N_ACTIONS - 1}")
        return x
    _check(np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating), arg,
           lambda: f"expected real numbers, got dtype {x.dtype}")
    _check(np.isfinite(x).all(), arg, "contains NaN or inf")
    return x


def _get(data, key):
    _check(hasattr(data, "keys") and key in data, "data",
           f"expected a dataset dict with {key!r} (see envs.make_dataset)")
    return data[key]


def _learner_obs(data, key, obs_dim=OBS_DIM):
    """data[key] (E, T, 28 joint or obs_dim) -> the learner's observations (E, T, obs_dim) float32."""
    x = _array(_get(data, key), f"data[{key!r}]", 3)
    if x.shape[-1] != obs_dim:                  # a simple_adversary joint observation: agent_0's columns
        _check(x.shape[-1] == JOINT_OBS_DIM and obs_dim == OBS_DIM, f"data[{key!r}]",
               f"expected (E, T, 28) joint or (E, T, {obs_dim}) learner observations, got {x.shape}")
        x = learner_obs(x)
    return x.astype(np.float32)


# --- VAE ---

def vae_nets(cfg):
    """(encoder, decoder) MLPs; the encoder's 2L outputs are (mu, logvar): as many as two heads of L."""
    return (MLP(ENCODER, (cfg.obs_dim, *cfg.hidden, 2 * cfg.latent_dim)),
            MLP(DECODER, (cfg.latent_dim, *cfg.hidden, cfg.obs_dim)))


def init_vae(cfg, rng, dtype=np.float32):
    """The VAE's parameters, PyTorch's default init (rng None: zeros, for WorldModel.load to fill)."""
    P = Params(merge_shapes(*(net.shapes() for net in vae_nets(cfg))), dtype)
    if rng is not None:
        for net in vae_nets(cfg):                 # the encoder's draws, then the decoder's
            net.init(P, rng)
    return P


def vae_loss(P, obs, eps, cfg=VAEConfig(), stats=None):
    """MSE(obs, dec(mu + std * eps)) + beta * KL, obs (N, obs_dim) and the noise eps (N, L) given.
    Zeroes P.grad, then fills it. -> (loss, P.grad); `stats` (a dict) receives "recon" and "kl"."""
    encoder, decoder = vae_nets(cfg)
    obs, eps = obs.T, eps.T                                          # columns: (obs_dim, N), (L, N)
    out, enc_cache = encoder.forward(P, obs)                         # (2L, N)
    mu, logvar = out[:cfg.latent_dim], out[cfg.latent_dim:]          # (L, N) each
    std = np.exp(0.5 * logvar)
    z = mu + std * eps                                               # the reparameterized sample
    rec, dec_cache = decoder.forward(P, z)                           # (obs_dim, N)
    recon, drec = mse_loss(rec, obs)
    n = obs.shape[1]
    var = std * std
    kl = float(-0.5 * (1.0 + logvar - mu * mu - var).sum() / n)     # summed over L, mean over the batch
    if stats is not None:
        stats["recon"], stats["kl"] = recon, kl
    P.zero_grad()                                                    # backward
    dz = decoder.backward(P, drec, dec_cache)                        # (L, N)
    dmu = dz + (cfg.beta / n) * mu
    dlogvar = dz * eps * (0.5 * std) + (cfg.beta / n) * 0.5 * (var - 1.0)
    encoder.backward(P, np.concatenate([dmu, dlogvar]), enc_cache)
    return recon + cfg.beta * kl, P.grad


class VAE:
    """A trained VAE: its config and parameters."""

    def __init__(self, cfg, P):
        self.cfg, self.P = cfg, P

    def encode(self, obs):
        """obs (..., obs_dim) -> mu (..., L): the deterministic latent the MDRNN and the agent use."""
        obs = _array(obs, "obs", np.ndim(obs), self.cfg.obs_dim)
        flat = obs.reshape(-1, self.cfg.obs_dim).astype(self.P.dtype, copy=False)
        out, _ = vae_nets(self.cfg)[0].forward(self.P, flat.T)       # (2L, N): mu, then logvar
        return out[:self.cfg.latent_dim].T.reshape(*obs.shape[:-1], self.cfg.latent_dim)

    def decode(self, z):
        """z (..., L) -> reconstructed observation (..., obs_dim)"""
        z = _array(z, "z", np.ndim(z), self.cfg.latent_dim)
        out, _ = vae_nets(self.cfg)[1].forward(self.P, z.reshape(-1, self.cfg.latent_dim).T)
        return out.T.reshape(*z.shape[:-1], self.cfg.obs_dim)


def vae_evaluate(vae, obs, eps):
    """On obs (N, obs_dim), noise eps fixed: the loss and its terms, MSE from mu (recon_mu), active dims."""
    stats = {}
    loss, _ = vae_loss(vae.P, obs, eps, vae.cfg, stats)
    mu = vae.encode(obs)
    recon_mu, _ = mse_loss(vae.decode(mu), obs)
    active = int((mu.var(axis=0) > ACTIVE_VAR).sum())
    return {"loss": loss, **stats, "recon_mu": recon_mu, "active_dims": active}


def train_vae(data, cfg=VAEConfig(), train=VAE_TRAIN, verbose=True, run_name="wm"):
    """Train the VAE on the learner's observations data["obs"] (E, T, 28 or 10). -> (VAE, history): per epoch
    train_loss and val_ loss, recon_mu, kl, active_dims; trivial_recon: val MSE of the mean observation."""
    obs = _learner_obs(data, "obs", cfg.obs_dim)
    tr, va = split_episodes(len(obs), train.val_fraction, np.random.default_rng(train.seed))
    X, Xv = obs[tr].reshape(-1, cfg.obs_dim), obs[va].reshape(-1, cfg.obs_dim)
    rng = np.random.default_rng([train.seed, STREAM_VAE])
    eps_val = np.random.default_rng([train.seed, STREAM_VAL]).standard_normal((len(Xv), cfg.latent_dim))
    eps_val = eps_val.astype(np.float32)
    vae = VAE(cfg, init_vae(cfg, rng))
    trivial, _ = mse_loss(np.broadcast_to(X.mean(axis=0), Xv.shape), Xv)
    hist = {"train_loss": [], "val_loss": [], "val_recon_mu": [], "val_kl": [], "val_active_dims": [],
            "trivial_recon": trivial}

    def steps(epoch):
        perm = rng.permutation(len(X))
        for start in range(0, len(X), train.batch_size):
            batch = X[perm[start:start + train.batch_size]]
            eps = rng.standard_normal((len(batch), cfg.latent_dim)).astype(np.float32)
            yield (epoch + start / len(X)) / train.epochs, vae_loss(vae.P, batch, eps, cfg)[0], len(batch)

    fit_loop(vae.P, train, "VAE", run_name, verbose, steps, lambda: vae_evaluate(vae, Xv, eps_val), hist)
    return vae, hist


# --- LSTM, gate by gate ---
LSTMCache = namedtuple("LSTMCache", "linear gates c tanh_c")


def lstm_shapes(input_dim, hidden, name=LSTM):
    # rows: the four gates i, f, g, o, each `hidden` tall; columns: [x, h]
    return {f"{name}.W": (4 * hidden, input_dim + hidden), f"{name}.b": (4 * hidden, 1)}


def torch_init(P, rng, name, fan_in):
    """PyTorch's default init of an nn.Linear or nn.LSTM: W and b ~ U(+-1/sqrt(fan_in)), W drawn (in, out)."""
    out, n_in = P[f"{name}.W"].shape
    P[f"{name}.W"] = torch_uniform(rng, fan_in, (n_in, out), P.dtype).T
    P[f"{name}.b"] = torch_uniform(rng, fan_in, (out,), P.dtype)[:, None]


def lstm_step_forward(x, h, c, P, name=LSTM):
    """One LSTM step.  x (I, B), h (H, B), c (H, B) -> h_next (H, B), c_next (H, B), cache
        [i; f; g; o] = W [x; h] + b          one matmul for all four gates
        i, f, o = sigmoid(.)  g = tanh(.)    input, forget, output gates; candidate cell
        c_next = f * c + i * g               the cell: a gated running sum, so its gradient
        h_next = o * tanh(c_next)            flows back through time multiplied only by f"""
    H = len(h)
    a, lin_cache = linear_forward(np.concatenate([x, h]), P[f"{name}.W"], P[f"{name}.b"])   # (4H, B)
    gates = 0.5 * (1.0 + np.tanh(0.5 * a))     # sigmoid, never overflowing: i, f, o (and g, overwritten:
    gates[2 * H:3 * H] = np.tanh(a[2 * H:3 * H])                     # one call on the block is cheaper)
    i, f, g, o = gates[:H], gates[H:2 * H], gates[2 * H:3 * H], gates[3 * H:]
    c_next = f * c + i * g
    tanh_c, _ = tanh_forward(c_next)
    h_next = o * tanh_c
    return h_next, c_next, LSTMCache(lin_cache, gates, c, tanh_c)


def lstm_step_backward(dh, dc, cache, P, name=LSTM):
    """dh, dc (H, B) w.r.t. h_next, c_next -> dx (I, B), dh_prev, dc_prev (H, B); dW, db ADDED into P.grad."""
    H = len(cache.c)
    i, f, g, o = (cache.gates[k * H:(k + 1) * H] for k in range(4))
    dc = dc + tanh_backward(dh * o, cache.tanh_c)                    # c_next feeds h_next too
    dgates = np.concatenate([dc * g, dc * cache.c, dc * i, dh * cache.tanh_c])   # d i, d f, d g, d o
    slope = cache.gates * (1 - cache.gates)                          # sigmoid' = s (1 - s) ...
    slope[2 * H:3 * H] = 1 - g * g                                   # ... and tanh' = 1 - g^2
    dxh, dW, db = linear_backward(dgates * slope, cache.linear)
    P.grad[f"{name}.W"] += dW
    P.grad[f"{name}.b"] += db
    return dxh[:-H], dxh[-H:], dc * f                                # dc_prev: through the forget gate


def lstm_sequence_forward(xs, h0, c0, P, name=LSTM):
    """xs (I, T, B), h0, c0 (H, B) -> hs (H, T, B) (h after each input), (h_T, c_T), caches."""
    _, T, B = xs.shape
    hs = np.empty((len(h0), T, B), dtype=np.result_type(xs, h0, P.dtype))
    h, c, caches = h0, c0, []
    for t in range(T):
        h, c, cache = lstm_step_forward(xs[:, t], h, c, P, name)
        hs[:, t] = h
        caches.append(cache)
    return hs, (h, c), caches


def lstm_sequence_backward(dhs, caches, P, dh_T=None, dc_T=None, name=LSTM):
    """Backprop through time. dhs (H, T, B): loss gradient w.r.t. every h output; dh_T, dc_T
    (optional): gradients w.r.t. the final state. -> dxs (I, T, B), dh0 (H, B), dc0 (H, B)."""
    H, T, B = dhs.shape
    dh_next = np.zeros((H, B), dhs.dtype) if dh_T is None else dh_T   # from the future: through h_{t+1}
    dc_next = np.zeros((H, B), dhs.dtype) if dc_T is None else dc_T   # ... and through the carried cell
    dxs = [None] * T
    for t in reversed(range(T)):
        dxs[t], dh_next, dc_next = lstm_step_backward(dhs[:, t] + dh_next, dc_next, caches[t], P, name)
    return np.stack(dxs, axis=1), dh_next, dc_next


# --- MDRNN: the mixture density head, its loss, the LSTM + head ---

def mdn_shapes(cfg, name=HEAD):
    out = cfg.n_components * (1 + 2 * cfg.latent_dim)     # logits, means, log std (the MSE reads no std)
    return {f"{name}.W": (out, cfg.hidden), f"{name}.b": (out, 1)}


def mdn_head_forward(h, P, cfg, base=None, name=HEAD):
    """h (H, N) -> logits (K, N), mu (K, D, N), cache. base (D, N), if given, is added to every
    component's mean (the residual head; d mu / d out stays the identity)."""
    K, D = cfg.n_components, cfg.latent_dim
    out, lin_cache = linear_forward(h, P[f"{name}.W"], P[f"{name}.b"])   # (K + 2KD, N)
    logits = out[:K]
    mu = out[K:K + K * D].reshape(K, D, out.shape[1])
    if base is not None:
        mu = mu + base
    return logits, mu, lin_cache


def mdn_head_backward(dlogits, dmu, cache, P, name=HEAD):
    """-> dh (H, N); the head's W and b gradients are ADDED into P.grad."""
    N = dlogits.shape[1]
    dlog_std = np.zeros_like(dmu).reshape(-1, N)                      # the unread log std rows
    dout = np.concatenate([dlogits, dmu.reshape(-1, N), dlog_std])    # (K + 2KD, N)
    dh, dW, db = linear_backward(dout, cache)
    P.grad[f"{name}.W"] += dW
    P.grad[f"{name}.b"] += db
    return dh


def mdn_loss(logits, mu, target):
    """The mixture's loss against target (D, N): MSE(sum_k pi_k mu_k, target), mean over every element (the
    paper's). -> loss, (dlogits, dmu)"""
    pi = np.exp(log_softmax(logits))                                  # (K, N)
    mean = (pi[:, None] * mu).sum(axis=0)                             # (D, N)
    loss, dmean = mse_loss(mean, target)
    dmu = pi[:, None] * dmean                                         # (K, D, N)
    dpi = (dmean * mu).sum(axis=1)                                    # (K, N)
    dlogits = pi * (dpi - (pi * dpi).sum(axis=0))                     # softmax backward
    return loss, (dlogits, dmu)


def init_mdrnn(cfg, rng, dtype=np.float32):
    """The MDRNN's parameters, PyTorch's default init (rng None: zeros, for WorldModel.load to fill)."""
    P = Params(merge_shapes(lstm_shapes(cfg.input_dim, cfg.hidden), mdn_shapes(cfg)), dtype)
    if rng is not None:
        torch_init(P, rng, LSTM, cfg.hidden)         # nn.LSTM's bound is 1/sqrt(hidden), not 1/sqrt(in)
        torch_init(P, rng, HEAD, cfg.hidden)
    return P


def time_major_columns(x):
    """(B, T, F) -> (F, T*B): one column per (t, b), in the order of the LSTM's hs (H, T, B)."""
    return x.transpose(2, 1, 0).reshape(x.shape[2], -1)


def mdrnn_inputs(z, actions, cfg):
    """z (..., L), actions (..., n_agents) ids -> the LSTM's inputs [z_t, a_t] (..., input_dim)"""
    code = action_code(actions, cfg.n_actions, z.dtype)                          # (..., n_agents, 1)
    return np.concatenate([z, code.reshape(*actions.shape[:-1], cfg.n_agents)], axis=-1)


def _mdrnn_forward(P, z, actions, cfg, h0, c0):
    """z (B, T, L), actions (B, T, n_agents), h0, c0 (H, B) -> the mixtures over every z_{t+1} (logits, mu)
    in time-major columns, (h_T, c_T), caches."""
    xs = mdrnn_inputs(z, actions, cfg).transpose(2, 1, 0)           # (I, T, B), the LSTM's columns
    hs, state, lstm_caches = lstm_sequence_forward(xs, h0, c0, P)   # (H, T, B): h_{t+1}
    base = time_major_columns(z) if cfg.residual else None          # (L, T*B)
    logits, mu, head_cache = mdn_head_forward(hs.reshape(cfg.hidden, -1), P, cfg, base)
    return (logits, mu), state, (lstm_caches, head_cache)


def mdrnn_loss(P, z, actions, z_next, cfg, state=None):
    """The loss over one window, forward and backward through time (P.grad zeroed, then filled). z, z_next
    (B, T, L), actions (B, T, n_agents), state (h0, c0) (B, H) or None (zeros) -> loss, P.grad, (h_T, c_T)"""
    B, T, _ = z.shape
    if state is None:
        state = (np.zeros((B, cfg.hidden), z.dtype), np.zeros((B, cfg.hidden), z.dtype))
    mixture, (h, c), (lstm_caches, head_cache) = _mdrnn_forward(P, z, actions, cfg, state[0].T, state[1].T)
    loss, grads = mdn_loss(*mixture, time_major_columns(z_next))
    P.zero_grad()
    dhs = mdn_head_backward(*grads, head_cache, P)                   # (H, T*B)
    lstm_sequence_backward(dhs.reshape(cfg.hidden, T, B), lstm_caches, P)
    return loss, P.grad, (h.T, c.T)


class MDRNN:
    """A trained MDRNN: its config and parameters."""

    def __init__(self, cfg, P):
        self.cfg, self.P = cfg, P

    def step(self, z, actions, h, c):
        """One online step: z (B, L), actions (B, n_agents) -> h, c (B, H)."""
        h, c, _ = lstm_step_forward(mdrnn_inputs(z, actions, self.cfg).T, h.T, c.T, self.P)
        return h.T, c.T

    def predict_mean(self, h, z):
        """h (B, H), the state after reading z_t (B, L) -> sum_k pi_k mu_k, the mean of z_{t+1} (B, L)"""
        logits, mu, _ = mdn_head_forward(h.T, self.P, self.cfg, z.T if self.cfg.residual else None)
        pi = np.exp(log_softmax(logits))                                 # (K, B)
        return (pi[:, None] * mu).sum(axis=0).T


def train_mdrnn(data, vae, cfg=MDRNNConfig(), train=MDRNN_TRAIN, verbose=True, run_name="wm"):
    """Train the MDRNN on the frozen VAE's latents: episodes walked window by window, (h, c) carried, one Adam
    step per window. -> (MDRNN, history): train_loss, val_loss; trivial_mse: val MSE of z_{t+1} = z_t."""
    check_latent_dims(vae.cfg, cfg)
    z = vae.encode(_learner_obs(data, "obs", vae.cfg.obs_dim))                   # (E, T, L)
    z_next = vae.encode(_learner_obs(data, "next_obs", vae.cfg.obs_dim))
    actions = _array(_get(data, "actions"), "data['actions']", 3, cfg.n_agents, ints=True).astype(np.int64)
    _check(actions.shape[:2] == z.shape[:2], "data['actions']",
           f"shape {actions.shape} does not match data['obs'] {z.shape[:2]}")
    E, T, _ = z.shape
    tr, va = split_episodes(E, train.val_fraction, np.random.default_rng(train.seed))
    rng = np.random.default_rng([train.seed, STREAM_MDRNN])
    mdrnn = MDRNN(cfg, init_mdrnn(cfg, rng))
    hist = {"train_loss": [], "val_loss": [], "trivial_mse": mse_loss(z[va], z_next[va])[0]}

    def steps(epoch):
        perm = rng.permutation(tr)
        for start in range(0, len(perm), train.batch_size):
            ep, state = perm[start:start + train.batch_size], None
            for t0 in range(0, T, cfg.window):
                w = slice(t0, t0 + cfg.window)
                loss, _, state = mdrnn_loss(mdrnn.P, z[ep, w], actions[ep, w], z_next[ep, w], cfg, state)
                yield (epoch + start / len(perm)) / train.epochs, loss, len(ep) * z[0, w].shape[0]

    def evaluate():              # whole episodes from h = c = 0: the state history of carried windows
        zeros = np.zeros((cfg.hidden, len(va)), z.dtype)
        mixture, _, _ = _mdrnn_forward(mdrnn.P, z[va], actions[va], cfg, zeros, zeros)
        return {"loss": mdn_loss(*mixture, time_major_columns(z_next[va]))[0]}

    fit_loop(mdrnn.P, train, "MDRNN", run_name, verbose, steps, evaluate, hist)
    return mdrnn, hist


# --- The world model: features for the agent, open-loop prediction, save / load ---

class WMFeatures:
    """The PPO feature extractor [z_t, h_t] of B worlds. Per step: feats = fx(obs) (remembers z_t), the env
    steps, fx.observe(joint_action) advances (h, c) with [z_t, a_t], then fx.reset(done)."""

    def __init__(self, wm, num_envs):
        _check(int(num_envs) >= 1, "num_envs", f"expected a positive int, got {num_envs}")
        self.wm, self.num_envs, self.dim = wm, int(num_envs), wm.feature_dim
        self.h = np.zeros((self.num_envs, wm.mdrnn.cfg.hidden), wm.mdrnn.P.dtype)
        self.c, self.z = np.zeros_like(self.h), None               # z: the z_t of the last __call__

    def reset(self, mask):
        """mask (B,) bool: zero h and c of the worlds whose episode ended."""
        mask = np.asarray(mask)
        _check(mask.shape == (self.num_envs,) and mask.dtype == bool, "mask",
               lambda: f"expected a ({self.num_envs},) bool array, got {mask.shape} {mask.dtype}")
        self.h[mask] = 0
        self.c[mask] = 0
        self.z = None if mask.all() else self.z

    def __call__(self, obs):
        """obs (B, obs_dim) -> features (B, L + H) float32"""
        self.z = self.wm.encode(_array(obs, "obs", 2, self.wm.vae.cfg.obs_dim, first=self.num_envs))
        return np.concatenate([self.z, self.h], axis=1).astype(np.float32)

    def observe(self, joint_action):
        """joint_action (B, n_agents) ids, the actions applied after the last __call__."""
        _check(self.z is not None, "observe", "call the extractor on the observation before its action")
        a = _array(joint_action, "joint_action", 2, self.wm.mdrnn.cfg.n_agents, self.num_envs, ints=True)
        self.h, self.c = self.wm.mdrnn.step(self.z, a, self.h, self.c)


class WorldModel:
    """The VAE and the MDRNN together."""
    KIND = "wm"

    def __init__(self, vae, mdrnn):
        check_latent_dims(vae.cfg, mdrnn.cfg)
        self.vae, self.mdrnn = vae, mdrnn

    @property
    def feature_dim(self):
        return self.vae.cfg.latent_dim + self.mdrnn.cfg.hidden

    def encode(self, obs):
        return self.vae.encode(obs)

    def feature_extractor(self, num_envs):
        return WMFeatures(self, num_envs)                 # h = c = 0, no z yet

    def predict(self, obs0, actions):
        """Open-loop rollout: obs0 (B, obs_dim), actions (B, k, n_agents) -> predicted observations (B, k,
        obs_dim). z_0 = mu(obs0), h = c = 0; each step z_{t+1} = the mixture mean, decoded."""
        obs0 = _array(obs0, "obs0", 2, self.vae.cfg.obs_dim)
        actions = _array(actions, "actions", 3, self.mdrnn.cfg.n_agents, first=obs0.shape[0], ints=True)
        B, k, _ = actions.shape
        z = self.encode(obs0)
        h = c = np.zeros((B, self.mdrnn.cfg.hidden), z.dtype)    # mdrnn.step returns new arrays
        zs = np.empty((B, k, z.shape[1]), z.dtype)
        for t in range(k):
            h, c = self.mdrnn.step(z, actions[:, t], h, c)
            z = self.mdrnn.predict_mean(h, z)
            zs[:, t] = z
        return self.vae.decode(zs)

    def n_params(self):
        return self.vae.P.size() + self.mdrnn.P.size()

    def param_breakdown(self):
        return param_breakdown(self.vae.cfg, self.mdrnn.cfg)

    # Save / load: one file of kind "wm", both parameter vectors (the VAE's, then the MDRNN's) and configs
    def save(self, path):
        both = Params(merge_shapes(self.vae.P.shapes, self.mdrnn.P.shapes), self.vae.P.dtype)
        both.flat[...] = np.concatenate([self.vae.P.flat, self.mdrnn.P.flat])
        save_params(path, both, self.KIND, {"vae": asdict(self.vae.cfg), "mdrnn": asdict(self.mdrnn.cfg)})

    @classmethod
    def load(cls, path, vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig()):
        """Raises ValueError if the file is not a WM of exactly these configs."""
        check_latent_dims(vae_cfg, mdrnn_cfg)
        loaded = load_params(path, cls.KIND, {"vae": asdict(vae_cfg), "mdrnn": asdict(mdrnn_cfg)})
        vae_P, mdrnn_P = init_vae(vae_cfg, None, loaded.dtype), init_mdrnn(mdrnn_cfg, None, loaded.dtype)
        _check(list(loaded.shapes.items()) == list(merge_shapes(vae_P.shapes, mdrnn_P.shapes).items()), path,
               "parameter shapes do not match the configs")
        vae_P.flat[...] = loaded.flat[:vae_P.flat.size]
        mdrnn_P.flat[...] = loaded.flat[vae_P.flat.size:]
        return cls(VAE(vae_cfg, vae_P), MDRNN(mdrnn_cfg, mdrnn_P))


def train_world_model(data, vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig(), vae_train=VAE_TRAIN,
                      mdrnn_train=MDRNN_TRAIN, seed=None, verbose=True, run_name="wm"):
    """Both stages: the VAE, then the MDRNN on its frozen latents. `seed` (if given) replaces both
    train configs' seeds. -> (WorldModel, {"vae": history, "mdrnn": history})"""
    check_latent_dims(vae_cfg, mdrnn_cfg)          # before the VAE's training, not after it
    if seed is not None:
        vae_train, mdrnn_train = replace(vae_train, seed=seed), replace(mdrnn_train, seed=seed)
    if verbose:
        print(param_table(vae_cfg, mdrnn_cfg), flush=True)
    vae, vae_hist = train_vae(data, vae_cfg, vae_train, verbose, run_name)
    mdrnn, mdrnn_hist = train_mdrnn(data, vae, mdrnn_cfg, mdrnn_train, verbose, run_name)
    return WorldModel(vae, mdrnn), {"vae": vae_hist, "mdrnn": mdrnn_hist}


def param_breakdown(vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig()):
    """{part: number of parameters} and the total: 370 + 320 + 760 + 363 = 1813; wm_configs(15): 3193."""
    check_latent_dims(vae_cfg, mdrnn_cfg)
    encoder, decoder = vae_nets(vae_cfg)
    d = {"vae encoder": encoder.n_params(), "vae decoder": decoder.n_params(),
         "mdrnn lstm": Params(lstm_shapes(mdrnn_cfg.input_dim, mdrnn_cfg.hidden)).size(),
         "mdrnn head": Params(mdn_shapes(mdrnn_cfg)).size()}
    d["total"] = sum(d.values())
    return d


def param_table(vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig()):
    rows = [f"  {k:<12} {v:5d}" for k, v in param_breakdown(vae_cfg, mdrnn_cfg).items()]
    return "\n".join(["WM parameters (index actions, one LSTM bias):", *rows,
                      f"  paper's WM   {PAPER_WM_PARAMS:5d}   SMAWM {PAPER_SMAWM_PARAMS}"])


if __name__ == "__main__":
    print(param_table())
