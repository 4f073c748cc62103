"""baselines.py -- the World Model baseline (WM) of Ha & Schmidhuber, by hand on the kit in smawm.py.

1. VAE: o_t (10) -> q(z | o) = N(mu, exp(logvar)), z (5) = mu + std * eps decoded back to o_t;
   loss MSE(o, dec(z)) + beta * KL(q(z | o) || N(0, I)).
2. MDRNN on the frozen z_t = mu(o_t): an LSTM (10) reads [z_t, a_t], a linear head turns h_{t+1} into a
   3-Gaussian mixture over z_{t+1}; loss MSE(sum_k pi_k mu_k, z_{t+1}) ("mse", the paper's) or the NLL,
   backprop through time step by step, truncated to windows.
The agent's features: [z_t, h_t] (15; 25 for wm_configs(15)). Float32 training, float64 gradient checks.
"""
from collections import namedtuple
from dataclasses import asdict, dataclass, replace

import numpy as np

from envs import learner_obs
from smawm import (MLP, N_ACTIONS, Params, TrainConfig, action_code, fit_loop, linear_backward,
                   linear_forward, load_params, log_softmax, merge_shapes, mse_loss, save_params,
                   split_episodes, tanh_backward, tanh_forward, torch_uniform)

OBS_DIM = 10                 # the learner's observation
JOINT_OBS_DIM = 28           # a dataset's observation: adversary_0 (8) | agent_0 (10) | agent_1 (10)
N_AGENTS = 3                 # joint action: adversary_0, agent_0, agent_1 (world order)
VAE_BETA = 0.01              # beta = 1 collapses the latent (docs/choices.md)
LOG_STD_MIN = -7.0           # mixture std >= exp(-7) ~ 1e-3: keeps the NLL finite
ACTIVE_VAR = 0.01            # a latent dim is "active" when Var_o[mu_d(o)] exceeds this (Burda et al.)
PAPER_WM_PARAMS = 2434
PAPER_SMAWM_PARAMS = 1590
ENCODER, DECODER, LSTM, HEAD = "vae.enc", "vae.dec", "mdrnn.lstm", "mdrnn.head"
STREAM_SPLIT, STREAM_VAE, STREAM_MDRNN, STREAM_VAL = 0, 1, 2, 3   # independent random streams per seed


def _check(ok, arg, msg, *args):
    if not ok:                              # msg.format(*args) only on failure: the checks run every step
        raise ValueError(f"{arg}: {msg.format(*args) if args else msg}")


# --- Configs ---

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
    def action_dim(self):
        return self.n_agents                # each agent's action id as one number, as SMAWM's

    @property
    def input_dim(self):
        return self.latent_dim + self.action_dim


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


VAE_TRAIN = TrainConfig(epochs=6, batch_size=512, lr=3e-3, lr_final=9e-4, keep_best=False)
MDRNN_TRAIN = TrainConfig(epochs=9, batch_size=64, lr=2e-2, lr_final=2e-3, max_grad_norm=1.0, keep_best=False)


# --- Input checks, and the epoch loop of both stages ---

def _array(x, arg, ndim, last=None, first=None, ints=False):
    """x as an array of ndim axes (first and last of the sizes given): finite reals, or (ints) action ids."""
    x = np.asarray(x)
    ok = x.ndim == ndim and (last is None or x.shape[-1] == last) and (first is None or x.shape[0] == first)
    _check(ok, arg, "expected a {}-d array ({} rows, last axis {}), got shape {}", ndim, first or "any",
           last or "any", x.shape)
    if ints:
        _check(np.issubdtype(x.dtype, np.integer), arg, "expected integer action ids, got dtype {}", x.dtype)
        _check(x.min(initial=0) >= 0 and x.max(initial=0) < N_ACTIONS, arg, "action ids must be in 0..{}",
               N_ACTIONS - 1)
        return x
    _check(np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating), arg,
           "expected real numbers, got dtype {}", x.dtype)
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

def vae_encoder(cfg):
    # one output layer of 2L values split into (mu, logvar): the same count as two heads of L
    return MLP(ENCODER, (cfg.obs_dim, *cfg.hidden, 2 * cfg.latent_dim))


def vae_decoder(cfg):
    return MLP(DECODER, (cfg.latent_dim, *cfg.hidden, cfg.obs_dim))


def vae_shapes(cfg):
    return merge_shapes(vae_encoder(cfg).shapes(), vae_decoder(cfg).shapes())


def init_vae(cfg, rng, dtype=np.float32):
    P = Params(vae_shapes(cfg), dtype)
    vae_encoder(cfg).init(P, rng)
    vae_decoder(cfg).init(P, rng)
    return P


def vae_encode(P, obs, cfg):
    """obs (obs_dim, N) -> mu (L, N), logvar (L, N), cache"""
    out, cache = vae_encoder(cfg).forward(P, obs)                    # (2L, N)
    return out[:cfg.latent_dim], out[cfg.latent_dim:], cache


def vae_loss(P, obs, eps, cfg=VAEConfig(), stats=None):
    """MSE(obs, dec(mu + std * eps)) + beta * KL, obs (N, obs_dim) and the noise eps (N, L) given.
    Zeroes P.grad, then fills it. -> (loss, P.grad); `stats` (a dict) receives "recon" and "kl"."""
    obs, eps = obs.T, eps.T                                          # columns: (obs_dim, N), (L, N)
    mu, logvar, enc_cache = vae_encode(P, obs, cfg)                  # (L, N) each
    std = np.exp(0.5 * logvar)
    z = mu + std * eps                                               # the reparameterized sample
    rec, dec_cache = vae_decoder(cfg).forward(P, z)                  # (obs_dim, N)
    recon, drec = mse_loss(rec, obs)
    n = obs.shape[1]
    var = std * std
    kl = float(-0.5 * (1.0 + logvar - mu * mu - var).sum() / n)     # summed over L, mean over the batch
    if stats is not None:
        stats["recon"], stats["kl"] = recon, kl

    P.zero_grad()
    dz = vae_decoder(cfg).backward(P, drec, dec_cache)               # (L, N)
    dmu = dz + (cfg.beta / n) * mu
    dlogvar = dz * eps * (0.5 * std) + (cfg.beta / n) * 0.5 * (var - 1.0)
    vae_encoder(cfg).backward(P, np.concatenate([dmu, dlogvar]), enc_cache)
    return recon + cfg.beta * kl, P.grad


class VAE:
    """A trained VAE: its config and parameters."""

    def __init__(self, cfg, P):
        self.cfg, self.P = cfg, P

    def encode(self, obs):
        """obs (..., obs_dim) -> mu (..., L): the deterministic latent the MDRNN and the agent use."""
        obs = _array(obs, "obs", np.ndim(obs), self.cfg.obs_dim)
        flat = obs.reshape(-1, self.cfg.obs_dim).astype(self.P.dtype, copy=False)
        mu, _, _ = vae_encode(self.P, flat.T, self.cfg)
        return mu.T.reshape(*obs.shape[:-1], self.cfg.latent_dim)

    def decode(self, z):
        """z (..., L) -> reconstructed observation (..., obs_dim)"""
        z = _array(z, "z", np.ndim(z), self.cfg.latent_dim)
        out, _ = vae_decoder(self.cfg).forward(self.P, z.reshape(-1, self.cfg.latent_dim).T)
        return out.T.reshape(*z.shape[:-1], self.cfg.obs_dim)


def vae_evaluate(vae, obs, eps):
    """Figures on obs (N, obs_dim) with fixed noise eps: the loss and its terms, the reconstruction MSE
    from the mean (recon_mu) and the number of active latent dims."""
    stats = {}
    loss, _ = vae_loss(vae.P, obs, eps, vae.cfg, stats)
    mu = vae.encode(obs)
    recon_mu, _ = mse_loss(vae.decode(mu), obs)
    active = int((mu.var(axis=0) > ACTIVE_VAR).sum())
    return {"loss": loss, **stats, "recon_mu": recon_mu, "active_dims": active}


def train_vae(data, cfg=VAEConfig(), train=VAE_TRAIN, verbose=True, run_name="wm"):
    """Train the VAE on the learner's observations data["obs"] (E, T, 28 or 10). -> (VAE, history):
    per-epoch train_loss / val_loss / val_recon_mu / val_kl / val_active_dims, and trivial_recon
    (the validation MSE of predicting the training mean observation)."""
    obs = _learner_obs(data, "obs", cfg.obs_dim)
    tr, va = split_episodes(len(obs), train.val_fraction, np.random.default_rng([train.seed, STREAM_SPLIT]))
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

def sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))        # never overflows, unlike 1 / (1 + exp(-x))


LSTMCache = namedtuple("LSTMCache", "linear gates c tanh_c")


def lstm_shapes(input_dim, hidden, name=LSTM):
    # rows: the four gates i, f, g, o, each `hidden` tall; columns: [x, h]
    return {f"{name}.W": (4 * hidden, input_dim + hidden), f"{name}.b": (4 * hidden, 1)}


def lstm_init(P, rng, name=LSTM):
    H4, IH = P[f"{name}.W"].shape
    H = H4 // 4                                # PyTorch: bound 1/sqrt(hidden); drawn as (in, out), transposed
    P[f"{name}.W"] = torch_uniform(rng, H, (IH, H4), P.dtype).T
    P[f"{name}.b"] = torch_uniform(rng, H, (H4,), P.dtype)[:, None]


def lstm_step_forward(x, h, c, P, name=LSTM):
    """One LSTM step.  x (I, B), h (H, B), c (H, B) -> h_next (H, B), c_next (H, B), cache

        [i; f; g; o] = W [x; h] + b          one matmul for all four gates
        i, f, o = sigmoid(.)  g = tanh(.)    input, forget, output gates; candidate cell
        c_next = f * c + i * g               the cell: a gated running sum, so its gradient
        h_next = o * tanh(c_next)            flows back through time multiplied only by f
    """
    H = len(h)
    a, lin_cache = linear_forward(np.concatenate([x, h]), P[f"{name}.W"], P[f"{name}.b"])   # (4H, B)
    gates = sigmoid(a)                                               # i, f, o (and g, overwritten:
    gates[2 * H:3 * H] = np.tanh(a[2 * H:3 * H])                     # one call on the block is cheaper)
    i, f, g, o = gates[:H], gates[H:2 * H], gates[2 * H:3 * H], gates[3 * H:]
    c_next = f * c + i * g
    tanh_c, _ = tanh_forward(c_next)
    h_next = o * tanh_c
    return h_next, c_next, LSTMCache(lin_cache, gates, c, tanh_c)


def lstm_step_backward(dh, dc, cache, P, name=LSTM):
    """dh, dc (H, B): gradients w.r.t. h_next and c_next -> dx (I, B), dh_prev (H, B), dc_prev (H, B).
    The gradients of W and b are ADDED into P.grad."""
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
    dxs = None
    for t in reversed(range(T)):
        dx, dh_next, dc_next = lstm_step_backward(dhs[:, t] + dh_next, dc_next, caches[t], P, name)
        if dxs is None:
            dxs = np.empty((len(dx), T, B), dx.dtype)
        dxs[:, t] = dx
    return dxs, dh_next, dc_next


# --- Mixture density head and its two losses ---

def mdn_shapes(cfg, name=HEAD):
    out = cfg.n_components * (1 + 2 * cfg.latent_dim)                 # logits, means, log std
    return {f"{name}.W": (out, cfg.hidden), f"{name}.b": (out, 1)}


MDNCache = namedtuple("MDNCache", "linear raw")


def mdn_head_forward(h, P, cfg, base=None, name=HEAD):
    """h (H, N) -> logits (K, N), mu (K, D, N), log_std (K, D, N), cache. base (D, N), if given, is added
    to every component's mean (the residual head; d mu / d out stays the identity)."""
    K, D = cfg.n_components, cfg.latent_dim
    out, lin_cache = linear_forward(h, P[f"{name}.W"], P[f"{name}.b"])   # (K + 2KD, N)
    N = out.shape[1]
    logits = out[:K]
    mu = out[K:K + K * D].reshape(K, D, N)
    if base is not None:
        mu = mu + base
    raw = out[K + K * D:].reshape(K, D, N) - LOG_STD_MIN
    log_std = LOG_STD_MIN + (np.maximum(raw, 0) + np.log1p(np.exp(-np.abs(raw))))   # softplus: a smooth floor
    return logits, mu, log_std, MDNCache(lin_cache, raw)


def mdn_head_backward(dlogits, dmu, dlog_std, cache, P, name=HEAD):
    """-> dh (H, N); the head's W and b gradients are ADDED into P.grad."""
    N = dlogits.shape[1]
    draw = dlog_std * sigmoid(cache.raw)                              # softplus' = sigmoid
    dout = np.concatenate([dlogits, dmu.reshape(-1, N), draw.reshape(-1, N)])   # (K + 2KD, N)
    dh, dW, db = linear_backward(dout, cache.linear)
    P.grad[f"{name}.W"] += dW
    P.grad[f"{name}.b"] += db
    return dh


def mdn_loss(logits, mu, log_std, target):
    """The mixture's loss against target (D, N): MSE(sum_k pi_k mu_k, target), mean over every element (the
    paper's); log_std gets no gradient. -> loss, (dlogits, dmu, dlog_std)"""
    pi = np.exp(log_softmax(logits))                                  # (K, N)
    mean = (pi[:, None] * mu).sum(axis=0)                             # (D, N)
    loss, dmean = mse_loss(mean, target)
    dmu = pi[:, None] * dmean                                         # (K, D, N)
    dpi = (dmean * mu).sum(axis=1)                                    # (K, N)
    dlogits = pi * (dpi - (pi * dpi).sum(axis=0))                     # softmax backward
    return loss, (dlogits, dmu, np.zeros_like(log_std))


# --- MDRNN: LSTM + head ---

def mdrnn_shapes(cfg):
    return merge_shapes(lstm_shapes(cfg.input_dim, cfg.hidden), mdn_shapes(cfg))


def init_mdrnn(cfg, rng, dtype=np.float32):
    P = Params(mdrnn_shapes(cfg), dtype)
    lstm_init(P, rng)
    out = P[f"{HEAD}.W"].shape[0]                    # nn.Linear's default, drawn as (in, out) and transposed
    P[f"{HEAD}.W"] = torch_uniform(rng, cfg.hidden, (cfg.hidden, out), P.dtype).T
    P[f"{HEAD}.b"] = torch_uniform(rng, cfg.hidden, (out,), P.dtype)[:, None]
    return P


def time_major_columns(x):
    """(B, T, F) -> (F, T*B): one column per (t, b), in the order of the LSTM's hs (H, T, B)."""
    B, T, F = x.shape
    return x.transpose(2, 1, 0).reshape(F, T * B)


def mdrnn_inputs(z, actions, cfg):
    """z (..., L), actions (..., n_agents) ids -> the LSTM's inputs [z_t, a_t] (..., input_dim)"""
    code = action_code(actions, cfg.n_actions, z.dtype)                          # (..., n_agents, 1)
    return np.concatenate([z, code.reshape(*actions.shape[:-1], cfg.action_dim)], axis=-1)


def _mdrnn_forward(P, z, actions, cfg, h0, c0):
    """z (B, T, L), actions (B, T, n_agents), h0, c0 (H, B) -> the mixtures over every z_{t+1}
    (logits, mu, log_std) in time-major columns, (h_T, c_T), caches."""
    xs = mdrnn_inputs(z, actions, cfg).transpose(2, 1, 0)           # (I, T, B), the LSTM's columns
    hs, state, lstm_caches = lstm_sequence_forward(xs, h0, c0, P)   # (H, T, B): h_{t+1}
    base = time_major_columns(z) if cfg.residual else None          # (L, T*B)
    logits, mu, log_std, head_cache = mdn_head_forward(hs.reshape(cfg.hidden, -1), P, cfg, base)
    return (logits, mu, log_std), state, (lstm_caches, head_cache)


def mdrnn_loss(P, z, actions, z_next, cfg, state=None):
    """The MDRNN's loss over one window, forward and backward through time. z, z_next (B, T, L),
    actions (B, T, n_agents); state = (h0, c0) (B, H) carried in (zeros if None). Zeroes P.grad, then
    fills it. -> (loss, P.grad, (h_T, c_T)) to carry into the next window."""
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
        logits, mu, _, _ = mdn_head_forward(h.T, self.P, self.cfg, z.T if self.cfg.residual else None)
        pi = np.exp(log_softmax(logits))                                 # (K, B)
        return (pi[:, None] * mu).sum(axis=0).T


def mdrnn_evaluate(mdrnn, z, actions, z_next):
    """Whole episodes from h = c = 0 (the state history of training with carried windows). -> {"loss"}"""
    cfg = mdrnn.cfg
    zeros = np.zeros((cfg.hidden, z.shape[0]), z.dtype)
    mixture, _, _ = _mdrnn_forward(mdrnn.P, z, actions, cfg, zeros, zeros)
    return {"loss": mdn_loss(*mixture, time_major_columns(z_next))[0]}


def train_mdrnn(data, vae, cfg=MDRNNConfig(), train=MDRNN_TRAIN, verbose=True, run_name="wm"):
    """Train the MDRNN on the frozen VAE's latents, batches of episodes walked window by window, (h, c)
    carried, one Adam step per window. -> (MDRNN, history): per-epoch train_loss / val_loss; trivial_mse:
    the validation score of z_{t+1} = z_t (persistence)."""
    check_latent_dims(vae.cfg, cfg)
    z = vae.encode(_learner_obs(data, "obs", vae.cfg.obs_dim))                   # (E, T, L)
    z_next = vae.encode(_learner_obs(data, "next_obs", vae.cfg.obs_dim))
    actions = _array(_get(data, "actions"), "data['actions']", 3, cfg.n_agents, ints=True)
    _check(actions.shape[:2] == z.shape[:2], "data['actions']",
           f"shape {actions.shape} does not match data['obs'] {z.shape[:2]}")
    actions = actions.astype(np.int64)
    E, T, _ = z.shape
    tr, va = split_episodes(E, train.val_fraction, np.random.default_rng([train.seed, STREAM_SPLIT]))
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

    fit_loop(mdrnn.P, train, "MDRNN", run_name, verbose, steps,
             lambda: mdrnn_evaluate(mdrnn, z[va], actions[va], z_next[va]), hist)
    return mdrnn, hist


# --- The world model: features for the agent, open-loop prediction, save / load ---

class WMFeatures:
    """The PPO feature extractor [z_t, h_t] of B worlds. Per step: feats = fx(obs) (remembers z_t), the env
    steps, fx.observe(joint_action) advances (h, c) with [z_t, a_t], then fx.reset(done)."""

    def __init__(self, wm, num_envs):
        _check(int(num_envs) >= 1, "num_envs", f"expected a positive int, got {num_envs}")
        self.wm, self.num_envs = wm, int(num_envs)
        self.dim = wm.feature_dim
        self.h = np.zeros((self.num_envs, wm.mdrnn.cfg.hidden), wm.mdrnn.P.dtype)
        self.c = np.zeros_like(self.h)
        self.z = None

    def reset(self, mask):
        """mask (B,) bool: zero h and c of the worlds whose episode ended."""
        mask = np.asarray(mask)
        _check(mask.shape == (self.num_envs,) and mask.dtype == bool, "mask",
               "expected a ({},) bool array, got {} {}", self.num_envs, mask.shape, mask.dtype)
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
        """Open-loop rollout: obs0 (B, obs_dim), actions (B, k, n_agents) -> predicted observations
        (B, k, obs_dim). z_0 = mu(obs0), h = c = 0 (nothing seen before obs0); each step z_{t+1} =
        the mixture mean, decoded to an observation."""
        obs0 = _array(obs0, "obs0", 2, self.vae.cfg.obs_dim)
        actions = _array(actions, "actions", 3, self.mdrnn.cfg.n_agents, first=obs0.shape[0], ints=True)
        B, k, _ = actions.shape
        z = self.encode(obs0)
        h = np.zeros((B, self.mdrnn.cfg.hidden), z.dtype)
        c = np.zeros_like(h)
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
    @staticmethod
    def _config(vae_cfg, mdrnn_cfg):
        return {"vae": asdict(vae_cfg), "mdrnn": asdict(mdrnn_cfg)}

    def save(self, path):
        both = Params(merge_shapes(self.vae.P.shapes, self.mdrnn.P.shapes), self.vae.P.dtype)
        both.flat[...] = np.concatenate([self.vae.P.flat, self.mdrnn.P.flat])
        save_params(path, both, self.KIND, self._config(self.vae.cfg, self.mdrnn.cfg))

    @classmethod
    def load(cls, path, vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig()):
        """Raises ValueError if the file is not a WM of exactly these configs."""
        check_latent_dims(vae_cfg, mdrnn_cfg)
        loaded = load_params(path, cls.KIND, cls._config(vae_cfg, mdrnn_cfg))
        vae_P = Params(vae_shapes(vae_cfg), loaded.dtype)
        mdrnn_P = Params(mdrnn_shapes(mdrnn_cfg), loaded.dtype)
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


# --- Parameter count ---

def param_breakdown(vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig()):
    """{part: number of parameters} and the total. The default WM: 370 + 320 + 760 + 363
    = 1813; wm_configs(15): 590 + 420 + 1160 + 1023 = 3193."""
    check_latent_dims(vae_cfg, mdrnn_cfg)
    d = {"vae encoder": vae_encoder(vae_cfg).n_params(),
         "vae decoder": vae_decoder(vae_cfg).n_params(),
         "mdrnn lstm": Params(lstm_shapes(mdrnn_cfg.input_dim, mdrnn_cfg.hidden)).size(),
         "mdrnn head": Params(mdn_shapes(mdrnn_cfg)).size()}
    d["total"] = sum(d.values())
    return d


def param_table(vae_cfg=VAEConfig(), mdrnn_cfg=MDRNNConfig()):
    d = param_breakdown(vae_cfg, mdrnn_cfg)
    lines = ["WM parameters (index actions, one LSTM bias):"]
    lines += [f"  {k:<12} {v:5d}" for k, v in d.items()]
    lines.append(f"  paper's WM   {PAPER_WM_PARAMS:5d}   SMAWM {PAPER_SMAWM_PARAMS}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(param_table())
