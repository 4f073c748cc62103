"""smawm.py -- a hand-written NumPy layer kit, and the SMAWM world model built on it.

Part 1, the kit. Every layer is a pair of plain functions in the style of CS231n's
layers.py: `*_forward(x, ...)` returns `(out, cache)` and `*_backward(dout, cache)`
returns the gradients of the input and of the layer's parameters. On top of them:

  Params     named parameter arrays that are views into ONE flat vector, with a
             gradient vector of the same layout -- so Adam, gradient clipping and
             saving are single vector operations.
  MLP        Linear -> [LayerNorm] -> act, ..., Linear, built from a tuple of sizes.
  Adam       with bias correction; clip_grad_norm; mse_loss.
  save_params / load_params   a checked .npz format (version, kind, config, checksum).
  grad_check                  central finite differences in float64.

Part 2, SMAWM (below the kit).

Initialization: Linear layers use PyTorch's default, W, b ~ U(-1/sqrt(fan_in), +1/sqrt(fan_in));
`init="orthogonal"` gives orthogonal weights with a gain and zero biases (what PPO wants).
LayerNorm starts as the identity (gain 1, bias 0).
"""
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass

import numpy as np

LN_EPS = 1e-5          # LayerNorm's epsilon, as in PyTorch
FORMAT_VERSION = 1     # of the parameter files written by save_params


# ----------------------------------------------------------------------------------
# Layers: forward returns (out, cache); backward takes (dout, cache).
# x may carry any number of leading axes: (B, I), (B, K, I), (B, K, K, I) ...
# ----------------------------------------------------------------------------------

def linear_forward(x, W, b):
    """out = x W + b.   x (..., I), W (I, O), b (O,) -> out (..., O)"""
    return x @ W + b, (x, W)


def linear_backward(dout, cache):
    """dout (..., O) -> dx (..., I), dW (I, O), db (O,)"""
    x, W = cache
    dx = dout @ W.T
    dW = x.reshape(-1, x.shape[-1]).T @ dout.reshape(-1, dout.shape[-1])
    db = dout.reshape(-1, dout.shape[-1]).sum(axis=0)
    return dx, dW, db


def layernorm_forward(x, g, b, eps=LN_EPS):
    """Normalize each feature vector to zero mean and unit variance, then scale and shift.
    x (..., F), g (F,), b (F,) -> out (..., F)"""
    mu = x.mean(axis=-1, keepdims=True)                      # (..., 1)
    xc = x - mu
    rstd = 1.0 / np.sqrt((xc * xc).mean(axis=-1, keepdims=True) + eps)
    xhat = xc * rstd                                         # (..., F)
    return xhat * g + b, (xhat, rstd, g)


def layernorm_backward(dout, cache):
    """The standard closed form: dx = rstd * (dxhat - mean(dxhat) - xhat * mean(dxhat * xhat))."""
    xhat, rstd, g = cache
    dxhat = dout * g
    dx = rstd * (dxhat - dxhat.mean(axis=-1, keepdims=True)
                 - xhat * (dxhat * xhat).mean(axis=-1, keepdims=True))
    F = dout.shape[-1]
    dg = (dout * xhat).reshape(-1, F).sum(axis=0)
    db = dout.reshape(-1, F).sum(axis=0)
    return dx, dg, db


def relu_forward(x):
    out = np.maximum(x, 0)
    return out, out            # the output is enough to know where the gradient flows


def relu_backward(dout, cache):
    return dout * (cache > 0)


def tanh_forward(x):
    out = np.tanh(x)
    return out, out


def tanh_backward(dout, cache):
    return dout * (1.0 - cache * cache)


ACTIVATIONS = {"relu": (relu_forward, relu_backward), "tanh": (tanh_forward, tanh_backward)}


def mse_loss(pred, target):
    """Mean over every element (batch and dims), as torch.nn.MSELoss. -> loss, dpred"""
    diff = pred - target
    return float((diff * diff).mean()), (2.0 / diff.size) * diff


# ----------------------------------------------------------------------------------
# Params: named views into one flat vector
# ----------------------------------------------------------------------------------

class Params:
    """A set of named arrays stored back to back in one flat vector `self.flat`.

    `P["enc.0.W"]` is a view into `P.flat`, and `P.grad["enc.0.W"]` a view into
    `P.grad_flat`, so an optimizer or a clipper touches the whole model in one op.
    Backward passes ADD into P.grad (a network used twice, like SMAWM's decoder,
    then gets the sum of both uses); call `zero_grad()` before each backward.
    """

    def __init__(self, shapes, dtype=np.float32):
        self.shapes = {name: tuple(int(d) for d in s) for name, s in shapes.items()}
        self.dtype = np.dtype(dtype)
        sizes = [int(np.prod(s)) for s in self.shapes.values()]
        self.flat = np.zeros(sum(sizes), dtype=self.dtype)
        self.grad_flat = np.zeros_like(self.flat)
        self._views, self.grad = {}, {}
        start = 0
        for (name, shape), n in zip(self.shapes.items(), sizes):
            self._views[name] = self.flat[start:start + n].reshape(shape)
            self.grad[name] = self.grad_flat[start:start + n].reshape(shape)
            start += n

    def __getitem__(self, name):
        return self._views[name]

    def __setitem__(self, name, value):
        self._views[name][...] = value       # write in place: the view must stay a view

    def __contains__(self, name):
        return name in self._views

    def names(self):
        return list(self.shapes)

    def size(self, prefix=""):
        """Number of scalars in the arrays whose names start with `prefix`."""
        return sum(int(np.prod(s)) for n, s in self.shapes.items() if n.startswith(prefix))

    def zero_grad(self):
        self.grad_flat[...] = 0

    def astype(self, dtype):
        """A copy in another dtype (float64 for gradient checks)."""
        other = Params(self.shapes, dtype)
        other.flat[...] = self.flat
        return other

    def copy(self):
        return self.astype(self.dtype)


def merge_shapes(*dicts):
    """Join several {name: shape} dicts, refusing a name that appears twice."""
    out = {}
    for d in dicts:
        for k, v in d.items():
            if k in out:
                raise ValueError(f"parameter name {k!r} is used twice")
            out[k] = v
    return out


# ----------------------------------------------------------------------------------
# Initialization
# ----------------------------------------------------------------------------------

def torch_uniform(rng, fan_in, shape, dtype):
    """PyTorch's nn.Linear default for both weight and bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / np.sqrt(fan_in)
    return rng.uniform(-bound, bound, size=shape).astype(dtype)


def orthogonal(rng, shape, gain, dtype):
    """A (rows, cols) matrix with orthonormal rows or columns, times `gain` (Saxe et al.)."""
    rows, cols = shape
    a = rng.standard_normal((max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))              # make the decomposition unique
    if rows < cols:
        q = q.T
    return (gain * q[:rows, :cols]).astype(dtype)


# ----------------------------------------------------------------------------------
# MLP
# ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class MLP:
    """Linear -> [LayerNorm] -> act for every hidden layer, then a linear output layer.

    sizes = (in, h1, ..., out). The MLP holds no arrays: its parameters live in a
    Params object under the names f"{name}.{i}.W" / ".b" (and ".g" / ".beta" for LayerNorm).
    """
    name: str
    sizes: tuple
    norm: bool = True
    act: str = "relu"

    def __post_init__(self):
        if len(self.sizes) < 2 or any(int(s) < 1 for s in self.sizes):
            raise ValueError(f"MLP {self.name!r}: sizes must be at least two positive ints, got {self.sizes}")
        if self.act not in ACTIVATIONS:
            raise ValueError(f"MLP {self.name!r}: act must be one of {list(ACTIVATIONS)}, got {self.act!r}")

    @property
    def n_layers(self):
        return len(self.sizes) - 1

    def shapes(self):
        s = {}
        for i, (fan_in, fan_out) in enumerate(zip(self.sizes[:-1], self.sizes[1:])):
            s[f"{self.name}.{i}.W"] = (fan_in, fan_out)
            s[f"{self.name}.{i}.b"] = (fan_out,)
            if self.norm and i < self.n_layers - 1:
                s[f"{self.name}.{i}.g"] = (fan_out,)
                s[f"{self.name}.{i}.beta"] = (fan_out,)
        return s

    def n_params(self):
        return sum(int(np.prod(v)) for v in self.shapes().values())

    def init(self, P, rng, init="torch", gains=None, out_gain=None):
        """Fill this MLP's arrays in P. init="torch" (PyTorch default) or "orthogonal"
        (hidden gain `gains`, default sqrt(2); output gain `out_gain`, default 1)."""
        for i, (fan_in, fan_out) in enumerate(zip(self.sizes[:-1], self.sizes[1:])):
            pre = f"{self.name}.{i}"
            if init == "torch":
                P[pre + ".W"] = torch_uniform(rng, fan_in, (fan_in, fan_out), P.dtype)
                P[pre + ".b"] = torch_uniform(rng, fan_in, (fan_out,), P.dtype)
            elif init == "orthogonal":
                last = i == self.n_layers - 1
                gain = (1.0 if out_gain is None else out_gain) if last else \
                    (np.sqrt(2.0) if gains is None else gains)
                P[pre + ".W"] = orthogonal(rng, (fan_in, fan_out), gain, P.dtype)
                P[pre + ".b"] = 0.0
            else:
                raise ValueError(f"init must be 'torch' or 'orthogonal', got {init!r}")
            if pre + ".g" in P:
                P[pre + ".g"] = 1.0
                P[pre + ".beta"] = 0.0

    def forward(self, P, x):
        """x (..., in) -> out (..., out), cache"""
        act_f = ACTIVATIONS[self.act][0]
        caches = []
        for i in range(self.n_layers):
            pre = f"{self.name}.{i}"
            x, c_lin = linear_forward(x, P[pre + ".W"], P[pre + ".b"])
            c_norm = c_act = None
            if i < self.n_layers - 1:
                if self.norm:
                    x, c_norm = layernorm_forward(x, P[pre + ".g"], P[pre + ".beta"])
                x, c_act = act_f(x)
            caches.append((c_lin, c_norm, c_act))
        return x, caches

    def backward(self, P, dout, caches):
        """dout (..., out) -> dx (..., in); parameter gradients are ADDED into P.grad."""
        act_b = ACTIVATIONS[self.act][1]
        for i in reversed(range(self.n_layers)):
            pre = f"{self.name}.{i}"
            c_lin, c_norm, c_act = caches[i]
            if c_act is not None:
                dout = act_b(dout, c_act)
            if c_norm is not None:
                dout, dg, db = layernorm_backward(dout, c_norm)
                P.grad[pre + ".g"] += dg
                P.grad[pre + ".beta"] += db
            dout, dW, db = linear_backward(dout, c_lin)
            P.grad[pre + ".W"] += dW
            P.grad[pre + ".b"] += db
        return dout


# ----------------------------------------------------------------------------------
# Optimization
# ----------------------------------------------------------------------------------

class Adam:
    """Adam (Kingma & Ba) with bias correction, on the whole flat parameter vector at once.
    `lr` may be changed between steps (learning-rate annealing)."""

    def __init__(self, P, lr=1e-3, betas=(0.9, 0.999), eps=1e-8):
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        self.P, self.lr, self.eps = P, lr, eps
        self.b1, self.b2 = betas
        self.m = np.zeros_like(P.flat)
        self.v = np.zeros_like(P.flat)
        self.t = 0

    def step(self):
        g = self.P.grad_flat
        self.t += 1
        self.m *= self.b1
        self.m += (1 - self.b1) * g
        self.v *= self.b2
        self.v += (1 - self.b2) * (g * g)
        m_hat_scale = 1.0 / (1 - self.b1 ** self.t)
        v_hat_scale = 1.0 / (1 - self.b2 ** self.t)
        self.P.flat -= (self.lr * m_hat_scale) * self.m / (np.sqrt(self.v * v_hat_scale) + self.eps)


def clip_grad_norm(P, max_norm):
    """Scale all gradients together so their global L2 norm is at most max_norm.
    Returns the norm before clipping (as torch.nn.utils.clip_grad_norm_)."""
    norm = float(np.sqrt(np.dot(P.grad_flat, P.grad_flat)))
    if norm > max_norm:
        P.grad_flat *= max_norm / (norm + 1e-6)
    return norm


def check_finite(value, what, step=None):
    """Stop a training run that has produced NaN or inf, saying which run and which step."""
    if not np.all(np.isfinite(value)):
        at = f" at step {step}" if step is not None else ""
        raise FloatingPointError(f"{what}: non-finite value{at}")


# ----------------------------------------------------------------------------------
# Saving and loading, refusing anything that does not match
# ----------------------------------------------------------------------------------

def _checksum(P):
    return hashlib.sha256(np.ascontiguousarray(P.flat).tobytes()).hexdigest()


def save_params(path, P, kind, config):
    """Write P to an .npz with a header: format version, model kind, its config (a
    JSON-able dict), the parameter shapes and a checksum. Atomic: temp file + rename."""
    meta = {"format_version": FORMAT_VERSION, "kind": kind, "config": config,
            "dtype": P.dtype.str, "shapes": {k: list(v) for k, v in P.shapes.items()},
            "sha256": _checksum(P)}
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, __meta__=np.array(json.dumps(meta, sort_keys=True)), flat=P.flat)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_params(path, kind, config):
    """Read a file written by save_params. Raises ValueError if it is unreadable or
    corrupted, of another format version or kind, or made with a different config."""
    try:
        with np.load(os.fspath(path), allow_pickle=False) as f:
            meta = json.loads(str(f["__meta__"]))
            flat = f["flat"]
    except Exception as e:      # a truncated zip, a missing key, bad JSON ...
        raise ValueError(f"{path}: not a readable parameter file ({type(e).__name__}: {e})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    if meta.get("kind") != kind:
        raise ValueError(f"{path}: holds a {meta.get('kind')!r} model, expected {kind!r}")
    want = json.loads(json.dumps(config, sort_keys=True))
    if meta.get("config") != want:
        raise ValueError(f"{path}: config {meta.get('config')} does not match the expected {want}")
    P = Params({k: tuple(v) for k, v in meta["shapes"].items()}, np.dtype(meta["dtype"]))
    if flat.shape != P.flat.shape or flat.dtype != P.dtype:
        raise ValueError(f"{path}: parameter vector of shape {flat.shape} {flat.dtype}, "
                         f"expected {P.flat.shape} {P.dtype}")
    P.flat[...] = flat
    if _checksum(P) != meta.get("sha256"):
        raise ValueError(f"{path}: checksum mismatch, the file is corrupted")
    return P


# ----------------------------------------------------------------------------------
# Gradient check
# ----------------------------------------------------------------------------------

def grad_check(f, P, h=1e-6, max_per_array=None, rng=None):
    """Compare analytic gradients with central finite differences (float64).

    f(P) -> (loss, grads), grads a {name: array} dict (often P.grad itself) computed
    by the analytic backward at the current values of P. Every entry of every array
    is perturbed (or a random `max_per_array` of them). Returns {name: relative error}
    where relative error = |g_analytic - g_numeric| / (|g_analytic| + |g_numeric|)
    as vector norms over the entries checked (0 when both gradients are 0).
    """
    if P.dtype != np.float64:
        raise ValueError(f"grad_check needs float64 parameters, got {P.dtype}")
    rng = np.random.default_rng(0) if rng is None else rng
    _, grads = f(P)
    analytic = {k: np.array(v, dtype=np.float64, copy=True) for k, v in grads.items()}
    errors = {}
    for name in P.names():
        x = P[name].reshape(-1)                       # a view: writing it perturbs P
        idx = np.arange(x.size)
        if max_per_array is not None and x.size > max_per_array:
            idx = rng.choice(x.size, max_per_array, replace=False)
        num = np.empty(idx.size)
        for n, i in enumerate(idx):
            old = x[i]
            x[i] = old + h
            lp, _ = f(P)
            x[i] = old - h
            lm, _ = f(P)
            x[i] = old
            num[n] = (lp - lm) / (2 * h)
        ana = analytic[name].reshape(-1)[idx]
        denom = np.linalg.norm(ana) + np.linalg.norm(num)
        errors[name] = 0.0 if denom == 0 else float(np.linalg.norm(ana - num) / denom)
    return errors
