"""Allocation-free numpy evaluation of the ensemble over K candidate setpoints (hot path).

The residual optimizer asks, at every 1 ms control step, for the next-step force
``f_hat(z_c) = f_z + mean_m delta_f_m(s, z_c)`` and the members' spread for K
candidate setpoints ``z_c`` around the DFC output, all sharing the same state
``s``. :class:`FastEnsemblePredictor` exploits that structure:

* Layer 1 is affine in the input ``x_n = ((s - mu_s)/sigma_s, (z_c - mu_a)/sigma_a)``,
  so its pre-activation splits into a part shared by all candidates and a
  rank-1 part,

      a1[m, k, :] = c[m] + z_n,k * w1a[m],    c[m] = s_n W1s[m] + b1[m],

  computed once per member (``c``: an ``n_state x H`` mat-vec) plus one outer
  product, instead of K ``(n_state+1) x H`` mat-vecs.
* Layers 2..L-1 are one batched GEMM over members each, ``(M, K, H) @ (M, H, H)``.
  Their bias rides along inside the GEMM: every activation buffer carries a
  trailing column of ones and every weight matrix a trailing bias row, so a
  layer costs exactly one ``np.matmul(..., out=)`` and one in-place ``np.maximum``.
* Only the ``f_z`` output column is evaluated in the last layer, with the
  target de-normalisation folded into its weights, so it yields ``delta_f`` in N.

Everything runs in float32 (the torch model's precision; float64 is ~2x slower
here, see :func:`time_predict`) in buffers preallocated for ``max_candidates``;
the views of those buffers for a given K are built once and cached, so a call
allocates no array memory. The state and candidates are normalised in float64
before the cast, so ``z ~ 0.1 m`` loses no precision against ``sigma_z ~ 1 mm``.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np

from vaicam.ma.layouts import ForcePredictor, StateLayout


class _Views(NamedTuple):
    """Buffer views for one candidate count K (built once per K, then reused)."""

    z64: np.ndarray        # (K,) float64 normalised candidates
    zn_flat: np.ndarray    # (K,) compute-dtype copy of z64
    zn: np.ndarray         # (1, K, 1) view of zn_flat, for broadcasting
    h1: np.ndarray         # (M, K, H1) layer-1 activations (without the ones column)
    layers: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]  # (h_in+1, W_aug, h_out)
    h_last: np.ndarray     # (M, K, H_last + 1) last hidden activations incl. ones
    y: np.ndarray          # (M, K, 1) per-member delta f_z [N]
    y2: np.ndarray         # (M, K) view of y
    mean: np.ndarray       # (K,) float64
    dev: np.ndarray        # (M, K) float64


class FastEnsemblePredictor:
    """:class:`~vaicam.ma.layouts.ForcePredictor` backed by a trained ensemble (numpy only).

    Args:
        model: an :class:`~vaicam.ma.ensemble.EnsembleModel` (or a
            :class:`~vaicam.ma.ensemble.BatchedEnsemble` together with ``layout``).
        max_candidates: largest K a call may pass.
        dtype: compute precision of the layers (float32 default; float64 possible).
        layout: only needed when ``model`` is a bare ``BatchedEnsemble``.
    """

    def __init__(self, model: Any, max_candidates: int = 256, dtype: Any = np.float32,
                 layout: StateLayout | None = None):
        module = getattr(model, "module", model)
        layout = layout if layout is not None else getattr(model, "layout", None)
        if layout is None:
            raise ValueError("FastEnsemblePredictor needs a layout (pass an EnsembleModel)")
        if max_candidates < 1:
            raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
        self.layout: StateLayout = layout
        self.max_candidates = int(max_candidates)
        self.dtype = np.dtype(dtype)
        ns, fi = layout.n_state, layout.force_index
        if module.n_in != ns + 1 or module.n_out != ns:
            raise ValueError(f"layout {layout.name!r} needs an ensemble {ns + 1} -> {ns}")
        if len(module.hidden) < 1:
            raise ValueError("FastEnsemblePredictor needs at least one hidden layer")

        def f64(t: Any) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float64)

        Ws = [f64(w) for w in module.weights]        # (M, n_{l-1}, n_l)
        bs = [f64(b)[:, 0, :] for b in module.biases]  # (M, n_l)
        x_mean, x_std = f64(module.x_mean), f64(module.x_std)
        y_mean, y_std = f64(module.y_mean), f64(module.y_std)
        self.members = M = module.members
        dt = self.dtype

        # Input normalisation, done in float64 on the (tiny) state and candidate vectors.
        self._mu_s, self._inv_sd_s = x_mean[:ns].copy(), 1.0 / x_std[:ns]
        self._mu_a, self._inv_sd_a = float(x_mean[ns]), float(1.0 / x_std[ns])
        # Layer 1 split into the state block (shared by candidates) and the action row.
        self._W1s = np.ascontiguousarray(Ws[0][:, :ns, :], dtype=dt)          # (M, ns, H1)
        self._w1a = np.ascontiguousarray(Ws[0][:, ns, :][:, None, :], dtype=dt)  # (M, 1, H1)
        self._b1 = np.ascontiguousarray(bs[0][:, None, :], dtype=dt)          # (M, 1, H1)
        self._c = np.empty((M, 1, Ws[0].shape[2]), dtype=dt)                  # c[m]
        self._c2 = self._c[:, 0, :]                                           # (M, H1) view
        self._s64 = np.empty(ns, dtype=np.float64)
        self._sn = np.empty(ns, dtype=dt)
        # Hidden layers 2..L-1 with the bias appended as a last weight row.
        self._W_aug = [np.ascontiguousarray(np.concatenate([W, b[:, None, :]], axis=1), dtype=dt)
                       for W, b in zip(Ws[1:-1], bs[1:-1], strict=True)]
        # Output layer: f_z column only, de-normalisation folded in -> delta f_z in N.
        sd_f, mu_f = y_std[fi], y_mean[fi]
        w_out = np.concatenate([Ws[-1][:, :, fi] * sd_f, (bs[-1][:, fi] * sd_f + mu_f)[:, None]],
                               axis=1)                                        # (M, H_last+1)
        self._w_out = np.ascontiguousarray(w_out[:, :, None], dtype=dt)       # (M, H_last+1, 1)
        # Activation buffers (M, K_max, H_l + 1); the trailing column is the constant 1.
        Kmax = self.max_candidates
        self._h = [np.empty((M, Kmax, h + 1), dtype=dt) for h in module.hidden]
        for h in self._h:
            h[:, :, -1] = 1.0
        self._z64 = np.empty(Kmax, dtype=np.float64)
        self._zn = np.empty(Kmax, dtype=dt)
        self._y = np.empty((M, Kmax, 1), dtype=dt)
        self._mean = np.empty(Kmax, dtype=np.float64)
        self._dev = np.empty((M, Kmax), dtype=np.float64)
        self._views: dict[int, _Views] = {}

    def _views_for(self, K: int) -> _Views:
        """Build (once) the buffer views for K candidates."""
        if not 1 <= K <= self.max_candidates:
            raise ValueError(f"got {K} candidates; this predictor was built for "
                             f"1..{self.max_candidates} (raise max_candidates)")
        hs = [h[:, :K, :] for h in self._h]
        layers = tuple((hs[i], self._W_aug[i], hs[i + 1][:, :, :-1]) for i in range(len(hs) - 1))
        v = _Views(z64=self._z64[:K], zn_flat=self._zn[:K], zn=self._zn[:K].reshape(1, K, 1), h1=hs[0][:, :, :-1],
                   layers=layers, h_last=hs[-1], y=self._y[:, :K, :], y2=self._y[:, :K, 0],
                   mean=self._mean[:K], dev=self._dev[:, :K])
        self._views[K] = v
        return v

    def predict_force(self, state: np.ndarray, z_cmd: np.ndarray,
                      out_mean: np.ndarray, out_spread: np.ndarray) -> None:
        """``out_mean[:K] = f_z + mean_m delta_f_m``, ``out_spread[:K] = std_m delta_f_m`` [N].

        See :meth:`vaicam.ma.layouts.ForcePredictor.predict_force`. Hot path: every
        operation writes into a preallocated buffer (``out=``).
        """
        K = z_cmd.shape[0]
        v = self._views.get(K)
        if v is None:
            v = self._views_for(K)
        # Normalised state s_n (float64 -> compute dtype) and c[m] = s_n W1s[m] + b1[m].
        np.subtract(state, self._mu_s, out=self._s64)
        np.multiply(self._s64, self._inv_sd_s, out=self._s64)
        np.copyto(self._sn, self._s64)
        np.matmul(self._sn, self._W1s, out=self._c2)
        np.add(self._c, self._b1, out=self._c)
        # Normalised candidates z_n,k.
        np.subtract(z_cmd, self._mu_a, out=v.z64)
        np.multiply(v.z64, self._inv_sd_a, out=v.z64)
        np.copyto(v.zn_flat, v.z64)
        # Layer 1: h1 = relu(c[m] + z_n,k * w1a[m])   (outer product, no GEMM needed).
        np.multiply(v.zn, self._w1a, out=v.h1)
        np.add(v.h1, self._c, out=v.h1)
        np.maximum(v.h1, 0.0, out=v.h1)
        # Layers 2..L-1: one batched GEMM each (bias via the ones column) + in-place ReLU.
        for h_in, W, h_out in v.layers:
            np.matmul(h_in, W, out=h_out)
            np.maximum(h_out, 0.0, out=h_out)
        # Output: per-member delta f_z [N] (de-normalisation folded into the weights).
        np.matmul(v.h_last, self._w_out, out=v.y)
        # Mean and population std over members, in float64.
        np.add.reduce(v.y2, axis=0, out=v.mean)
        np.multiply(v.mean, 1.0 / self.members, out=v.mean)
        np.subtract(v.y2, v.mean, out=v.dev)
        np.multiply(v.dev, v.dev, out=v.dev)
        # (Slicing the caller's arrays is skipped when they are exactly K long.)
        om = out_mean if out_mean.shape[0] == K else out_mean[:K]
        osp = out_spread if out_spread.shape[0] == K else out_spread[:K]
        np.add.reduce(v.dev, axis=0, out=osp)
        np.multiply(osp, 1.0 / self.members, out=osp)
        np.sqrt(osp, out=osp)
        np.add(v.mean, float(state[self.layout.force_index]), out=om)


def time_predict(pred: ForcePredictor, K: int, n: int = 2000, seed: int = 0) -> float:
    """Median wall time of one ``predict_force`` call with K candidates [microseconds].

    Uses a plausible contact state (z = 0.095 m, f_z = 12 N, v = 0.2 m/s) and
    candidates spanning +-3 mm; the calls are timed in 10 blocks of ``n/10``.
    """
    state = np.zeros(pred.layout.n_state)
    values = {"z_m": 0.095, "zdot_mps": 0.0, "v_tan_mps": 0.2, "f_z_n": 12.0}
    for i, name in enumerate(pred.layout.state_columns):
        state[i] = values.get(name, 0.0)
    z = 0.093 + np.linspace(-0.003, 0.003, K) + 1e-6 * np.random.default_rng(seed).random(K)
    out_mean, out_spread = np.empty(K), np.empty(K)
    for _ in range(min(200, n)):
        pred.predict_force(state, z, out_mean, out_spread)
    block = max(1, n // 10)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        for _ in range(block):
            pred.predict_force(state, z, out_mean, out_spread)
        times.append((time.perf_counter() - t0) / block)
    return float(np.median(times) * 1e6)
