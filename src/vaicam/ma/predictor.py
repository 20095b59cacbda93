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


class _Buffers(NamedTuple):
    """Contiguous work buffers for one candidate count K (allocated once per K)."""

    zaug: np.ndarray       # (K, 2): [z_n,k, 1], compute dtype
    z64: np.ndarray        # (K,) float64 scratch for the candidate normalisation
    hs: tuple[np.ndarray, ...]           # per hidden layer (M, K, H_l + 1), last column == 1
    outs: tuple[np.ndarray, ...]         # GEMM targets hs[l+1][:, :, :-1] (views)
    zeros: tuple[np.ndarray, ...]        # (M, K, H_l + 1) zeros, ReLU operand
    y: np.ndarray          # (M, K, 1) per-member delta f_z [N]
    y2: np.ndarray         # (M, K) view of y
    mean: np.ndarray       # (K,) float64
    dev: np.ndarray        # (M, K) float64


class FastEnsemblePredictor:
    """:class:`~vaicam.ma.layouts.ForcePredictor` backed by a trained ensemble (numpy only).

    Per call with K candidates (M members, H units per hidden layer), in order:

    1. ``s_n = (s - mu_s) / sigma_s`` and ``c[m] = [s_n, 1] @ [W1s[m]; b1[m]]``
       (one ``(n_state+1) x H`` mat-vec per member: the state's share of layer 1);
    2. ``h1[m] = relu([z_n, 1] @ [w1a[m]; c[m]])`` (a ``K x 2 x H`` GEMM = the outer
       product ``z_n w1a[m]^T`` plus ``c[m]`` broadcast, in one BLAS call);
    3. ``h_l[m] = relu([h_{l-1}[m], 1] @ [W_l[m]; b_l[m]])``, ``l = 2..L-1``;
    4. ``delta_f[m] = [h_{L-1}[m], 1] @ [W_L[m, :, f]; b_L[m, f]] * sigma_f + mu_f``;
    5. ``out_mean = f_z + mean_m delta_f[m]``, ``out_spread = std_m delta_f[m]`` (float64).

    The buffers for a K are allocated on the first call with that K (or by
    :meth:`prepare`); later calls with that K allocate no array memory.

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
        self.dtype = dt = np.dtype(dtype)
        ns, fi = layout.n_state, layout.force_index
        if module.n_in != ns + 1 or module.n_out != ns:
            raise ValueError(f"layout {layout.name!r} needs an ensemble {ns + 1} -> {ns}")
        if len(module.hidden) < 1:
            raise ValueError("FastEnsemblePredictor needs at least one hidden layer")

        def f64(t: Any) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float64)

        Ws = [f64(w) for w in module.weights]          # (M, n_{l-1}, n_l)
        bs = [f64(b)[:, 0, :] for b in module.biases]  # (M, n_l)
        x_mean, x_std = f64(module.x_mean), f64(module.x_std)
        y_mean, y_std = f64(module.y_mean), f64(module.y_std)
        self.members = M = module.members
        self.hidden = tuple(module.hidden)
        self._force_index = fi
        self._inv_m = 1.0 / M

        def ones_col(a: np.ndarray, one: float) -> np.ndarray:
            """Append a last column: 0 for weight rows, ``one`` for the bias row."""
            pad = np.zeros((*a.shape[:-1], 1))
            pad[..., -1, 0] = one
            return np.concatenate([a, pad], axis=-1)

        # Input normalisation, done in float64 on the (tiny) state and candidate vectors.
        self._mu_s, self._inv_sd_s = x_mean[:ns].copy(), 1.0 / x_std[:ns]
        self._mu_a, self._inv_sd_a = float(x_mean[ns]), float(1.0 / x_std[ns])
        self._s64 = np.empty(ns, dtype=np.float64)
        self._sn_aug = np.ones(ns + 1, dtype=dt)                            # [s_n, 1]
        self._sn = self._sn_aug[:ns]
        # Layer 1, state block with the bias row: (M, ns+1, H1+1); its ones column
        # gives c[m, H1] = 1, which then becomes the ones column of h1.
        W1s = np.concatenate([Ws[0][:, :ns, :], bs[0][:, None, :]], axis=1)
        self._W1s_aug = np.ascontiguousarray(ones_col(W1s, 1.0), dtype=dt)
        # L1[m] = [w1a[m]; c[m]] (M, 2, H1+1): row 0 = action row of W1 (0 in the
        # ones column), row 1 = c[m], rewritten by every call.
        self._L1 = np.zeros((M, 2, self.hidden[0] + 1), dtype=dt)
        self._L1[:, 0, :-1] = Ws[0][:, ns, :]
        self._c = self._L1[:, 1, :]
        # Hidden layers 2..L-1 with the bias appended as a last weight row.
        self._W_aug = tuple(
            np.ascontiguousarray(np.concatenate([W, b[:, None, :]], axis=1), dtype=dt)
            for W, b in zip(Ws[1:-1], bs[1:-1], strict=True))
        # Output layer: f_z column only, de-normalisation folded in -> delta f_z in N.
        sd_f, mu_f = y_std[fi], y_mean[fi]
        w_out = np.concatenate([Ws[-1][:, :, fi] * sd_f,
                                (bs[-1][:, fi] * sd_f + mu_f)[:, None]], axis=1)
        self._w_out = np.ascontiguousarray(w_out[:, :, None], dtype=dt)     # (M, H_last+1, 1)
        self._buffers: dict[int, _Buffers] = {}

    def prepare(self, *Ks: int) -> None:
        """Allocate the work buffers for these candidate counts now (not on first use)."""
        for K in Ks:
            self._buffers_for(int(K))

    def _buffers_for(self, K: int) -> _Buffers:
        if not 1 <= K <= self.max_candidates:
            raise ValueError(f"got {K} candidates; this predictor was built for "
                             f"1..{self.max_candidates} (raise max_candidates)")
        buf = self._buffers.get(K)
        if buf is not None:
            return buf
        M, dt = self.members, self.dtype
        zaug = np.ones((K, 2), dtype=dt)
        hs = tuple(np.ones((M, K, h + 1), dtype=dt) for h in self.hidden)
        buf = _Buffers(zaug=zaug, z64=np.empty(K), hs=hs,
                       outs=tuple(h[:, :, :-1] for h in hs[1:]),
                       zeros=tuple(np.zeros_like(h) for h in hs),
                       y=np.empty((M, K, 1), dtype=dt), y2=None, mean=np.empty(K),
                       dev=np.empty((M, K)))
        buf = buf._replace(y2=buf.y[:, :, 0])
        self._buffers[K] = buf
        return buf

    def predict_force(self, state: np.ndarray, z_cmd: np.ndarray,
                      out_mean: np.ndarray, out_spread: np.ndarray) -> None:
        """``out_mean[:K] = f_z + mean_m delta_f_m``, ``out_spread[:K] = std_m delta_f_m`` [N].

        See :meth:`vaicam.ma.layouts.ForcePredictor.predict_force`. Hot path: every
        operation writes into a preallocated buffer (``out=``); the number of numpy
        calls is kept small on purpose (each costs ~1 us, as much as the GEMMs at K=5).
        """
        K = z_cmd.shape[0]
        b = self._buffers.get(K)
        if b is None:
            b = self._buffers_for(K)
        # 1. s_n (float64, then cast by the ufunc) and c[m] = [s_n, 1] @ [W1s; b1].
        np.subtract(state, self._mu_s, out=self._s64)
        np.multiply(self._s64, self._inv_sd_s, out=self._sn)
        np.matmul(self._sn_aug, self._W1s_aug, out=self._c)
        # 2. Layer 1 for all candidates: h1 = relu([z_n, 1] @ [w1a; c]).
        np.subtract(z_cmd, self._mu_a, out=b.z64)
        np.multiply(b.z64, self._inv_sd_a, out=b.zaug[:, 0])
        h = b.hs[0]
        np.matmul(b.zaug, self._L1, out=h)
        # ReLU against a zeros array of the same shape: ~2x faster than a scalar 0.
        np.maximum(h, b.zeros[0], out=h)
        # 3. Layers 2..L-1: one batched GEMM each (bias via the ones column) + ReLU.
        for W, out, h_next, zeros in zip(self._W_aug, b.outs, b.hs[1:], b.zeros[1:],
                                         strict=True):
            np.matmul(h, W, out=out)
            np.maximum(h_next, zeros, out=h_next)
            h = h_next
        # 4. Per-member delta f_z [N] (de-normalisation folded into the weights).
        np.matmul(h, self._w_out, out=b.y)
        # 5. Mean and population std over members, in float64.
        np.add.reduce(b.y2, axis=0, out=b.mean)
        np.multiply(b.mean, self._inv_m, out=b.mean)
        np.subtract(b.y2, b.mean, out=b.dev)
        np.multiply(b.dev, b.dev, out=b.dev)
        # (Slicing the caller's arrays is skipped when they are exactly K long.)
        om = out_mean if out_mean.shape[0] == K else out_mean[:K]
        osp = out_spread if out_spread.shape[0] == K else out_spread[:K]
        np.add.reduce(b.dev, axis=0, out=osp)
        np.multiply(osp, self._inv_m, out=osp)
        np.sqrt(osp, out=osp)
        np.add(b.mean, state[self._force_index], out=om)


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
