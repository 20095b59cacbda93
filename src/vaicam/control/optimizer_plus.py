"""VAICAM+: the residual optimizer using more of what the ensemble knows (issue 8 item 4).

:class:`VaicamPlusOptimizer` is a :class:`~vaicam.control.optimizer.ResidualOptimizer`
(same grid ``B_rho``, same regulariser ``Omega_k``, same search modes and fallback)
with three switchable additions, all configured by
:class:`~vaicam.config.OptimizerPlusConfig` (``cfg.optimizer_plus``, used only by the
``"vaicam_plus"`` controller):

1. **Spread term** (``spread_weight`` = lambda [N/N]): the cost becomes

       L_k(r) = |f_ref - f_hat(s, x_f + r)| + lambda * sigma(s, x_f + r) + Omega_k(r)

   with ``sigma`` the members' standard deviation of the predicted force: avoid
   candidates on which the members disagree.

2. **Residual bleed** (``bleed_rate_hz`` > 0): when a trusted residual is applied, a
   fraction ``b = bleed_rate_hz * dt * r`` (only while ``|r| >= bleed_threshold * rho``)
   is moved from the residual into the DFC setpoint ``z_ref`` in the same period:
   ``x_f += b``, ``r -= b``, so ``x_c = x_f + r`` is unchanged at the transfer
   (bumpless), the applied residual only shrinks (``|r - b| <= |r| <= rho``: the
   supervisor's hard bound holds) and the optimizer's ``r*(k-1)`` becomes ``r - b``.
   A residual pinned at ``+-rho`` therefore re-centres while the DFC setpoint follows
   it; the total shift of ``z_ref`` is capped at ``+-bleed_max_m`` per contact. The
   controller side lives in
   :class:`~vaicam.control.force_controller.ForceTrackingController`, which reads
   ``bleed_rate_hz``, ``bleed_threshold`` and ``bleed_max_m`` from this optimizer
   (a plain ``ResidualOptimizer`` has none: no bleed for ORACLE/VAICAM).

3. **Lookahead** (``lookahead_steps`` H > 1): each candidate setpoint is held for H
   steps and the model is rolled on its own full-state predictions
   (``s_{j+1} = s_j + delta_s_hat(s_j, x_f + r)``); the force term is the mean over
   ``j = 1..H`` of ``|f_ref - f_hat_j|`` ('uniform') or ``|f_ref - f_hat_H|``
   ('terminal'), with ``f_ref`` held (the optimizer only knows the present
   reference). Needs a :class:`DeltaStatePredictor` (``rollout=``), e.g.
   :class:`EnsembleRollout` built from the trained ensemble's weights.
   ``last_f_hat_n`` / ``last_spread_n`` stay the one-step prediction at the chosen
   candidate (what the supervisor checks).

With all three off (``spread_weight = 0``, ``bleed_rate_hz = 0``, ``lookahead_steps = 1``)
the optimizer is bit-identical to ``ResidualOptimizer`` (same predictor calls, same
IEEE operations, same tie-breaking; the tests check this in closed loop).

Search: 'coarse_to_fine' keeps the base refinement (sign changes of the signed
force error, kinks, discrete descent on the full cost); with the spread term the
cost is no longer piecewise linear, so the search can miss the dense argmin by a
few cells more often than VAICAM's (measured in ``docs/vaicam_plus.md``). 'dense'
evaluates all N candidates through the same per-candidate code path.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

import numpy as np

from vaicam.config import OptimizerConfig, OptimizerPlusConfig
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.errors import ConfigError
from vaicam.ma.layouts import ForcePredictor, StateLayout


class DeltaStatePredictor(Protocol):
    """Full-state one-step model for the lookahead (per-candidate states)."""

    layout: StateLayout

    def predict_delta_state(self, states: np.ndarray, z_cmd: np.ndarray,
                            out_delta: np.ndarray, out_spread_f: np.ndarray) -> None:
        """``out_delta[:K] = mean_m delta_s_m(states[k], z_cmd[k])`` (K, n_state) and
        ``out_spread_f[:K]`` = the members' std of delta f_z [N]; ``states`` is (K, n_state)."""
        ...


class _RollBuffers(NamedTuple):
    x64: np.ndarray                  # (K, ns + 1) centred inputs, float64
    xaug: np.ndarray                 # (K, ns + 2) [x - mu, 1], compute dtype
    hs: tuple[np.ndarray, ...]       # (M, K, H_l + 1), last column == 1
    outs: tuple[np.ndarray, ...]     # GEMM targets hs[l][:, :, :-1], l >= 1
    zeros: tuple[np.ndarray, ...]
    y: np.ndarray                    # (M, K, ns) per-member delta s (SI)
    mean: np.ndarray                 # (K, ns)
    dev: np.ndarray                  # (M, K) deviations of delta f_z


class EnsembleRollout:
    """:class:`DeltaStatePredictor` from a trained ensemble (numpy, float32, no torch per call).

    Unlike :class:`~vaicam.ma.predictor.FastEnsemblePredictor` every candidate row
    has its own state (needed after the first rolled step), so layer 1 is a plain
    ``(K, n_state + 2) @ (M, n_state + 2, H1 + 1)`` GEMM (normalisation folded into
    the weights, the bias carried by a ones column) and the output keeps all
    ``n_state`` columns. Buffers are allocated once per K.

    Args:
        model: an :class:`~vaicam.ma.ensemble.EnsembleModel`.
        dtype: compute precision (float32, as the torch model).
    """

    def __init__(self, model: Any, dtype: Any = np.float32) -> None:
        module = model.module
        self.layout: StateLayout = model.layout
        ns = self.layout.n_state
        if module.n_in != ns + 1 or module.n_out != ns:
            raise ValueError(f"layout {self.layout.name!r} needs an ensemble {ns + 1} -> {ns}")

        def f64(t: Any) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float64)

        Ws = [f64(w) for w in module.weights]
        bs = [f64(b)[:, 0, :] for b in module.biases]
        x_mean, x_std = f64(module.x_mean), f64(module.x_std)
        y_mean, y_std = f64(module.y_mean), f64(module.y_std)
        self.members = M = module.members
        self.hidden = H = tuple(module.hidden)
        self.dtype = dt = np.dtype(dtype)
        self._ns = ns
        self._fi = self.layout.force_index
        self._mu = x_mean.copy()
        W1 = np.zeros((M, ns + 2, H[0] + 1))
        W1[:, :ns + 1, :-1] = Ws[0] / x_std[None, :, None]
        W1[:, ns + 1, :-1] = bs[0]
        W1[:, ns + 1, -1] = 1.0
        self._W1 = np.ascontiguousarray(W1, dtype=dt)
        self._W_aug = tuple(
            np.ascontiguousarray(np.concatenate([W, b[:, None, :]], axis=1), dtype=dt)
            for W, b in zip(Ws[1:-1], bs[1:-1], strict=True))
        w_out = np.concatenate([Ws[-1] * y_std[None, None, :],
                                (bs[-1] * y_std[None, :] + y_mean[None, :])[:, None, :]], axis=1)
        self._w_out = np.ascontiguousarray(w_out, dtype=dt)          # (M, H_last + 1, ns)
        self._inv_m = 1.0 / M
        self._buffers: dict[int, _RollBuffers] = {}

    def _buffers_for(self, K: int) -> _RollBuffers:
        b = self._buffers.get(K)
        if b is None:
            M, dt, ns = self.members, self.dtype, self._ns
            hs = tuple(np.ones((M, K, h + 1), dtype=dt) for h in self.hidden)
            b = _RollBuffers(x64=np.empty((K, ns + 1)), xaug=np.ones((K, ns + 2), dtype=dt),
                             hs=hs, outs=tuple(h[:, :, :-1] for h in hs[1:]),
                             zeros=tuple(np.zeros_like(h) for h in hs),
                             y=np.empty((M, K, ns), dtype=dt), mean=np.empty((K, ns)),
                             dev=np.empty((M, K)))
            self._buffers[K] = b
        return b

    def predict_delta_state(self, states: np.ndarray, z_cmd: np.ndarray,
                            out_delta: np.ndarray, out_spread_f: np.ndarray) -> None:
        """See :class:`DeltaStatePredictor`."""
        K = z_cmd.shape[0]
        b = self._buffers_for(K)
        ns = self._ns
        x64 = b.x64
        x64[:, :ns] = states[:K]
        x64[:, ns] = z_cmd
        np.subtract(x64, self._mu, out=x64)
        b.xaug[:, :ns + 1] = x64
        h = b.hs[0]
        np.matmul(b.xaug, self._W1, out=h)
        np.maximum(h, b.zeros[0], out=h)
        for W, out, h_next, zeros in zip(self._W_aug, b.outs, b.hs[1:], b.zeros[1:],
                                         strict=True):
            np.matmul(h, W, out=out)
            np.maximum(h_next, zeros, out=h_next)
            h = h_next
        np.matmul(h, self._w_out, out=b.y)
        np.add.reduce(b.y, axis=0, out=b.mean)            # float32 -> float64 on store
        np.multiply(b.mean, self._inv_m, out=b.mean)
        out_delta[:K] = b.mean
        np.subtract(b.y[:, :, self._fi], b.mean[:, self._fi], out=b.dev)
        np.multiply(b.dev, b.dev, out=b.dev)
        sp = out_spread_f[:K]
        np.add.reduce(b.dev, axis=0, out=sp)
        np.multiply(sp, self._inv_m, out=sp)
        np.sqrt(sp, out=sp)


class LinearDeltaStateModel:
    """Analytic :class:`DeltaStatePredictor` and :class:`ForcePredictor`: ``delta_s = A s + b z + c``.

    For tests of the lookahead (the optimum of a known linear system is computable by
    hand) and as a stand-in. ``spread_n`` is reported as the force spread.
    """

    def __init__(self, layout: StateLayout, A: np.ndarray, b: np.ndarray, c: np.ndarray,
                 spread_n: float = 0.0) -> None:
        ns = layout.n_state
        self.layout = layout
        self.A = np.asarray(A, dtype=np.float64).reshape(ns, ns)
        self.b = np.asarray(b, dtype=np.float64).reshape(ns)
        self.c = np.asarray(c, dtype=np.float64).reshape(ns)
        self.spread_n = float(spread_n)
        self._fi = layout.force_index

    def predict_delta_state(self, states, z_cmd, out_delta, out_spread_f) -> None:
        K = z_cmd.shape[0]
        out_delta[:K] = states[:K] @ self.A.T + z_cmd[:, None] * self.b + self.c
        out_spread_f[:K] = self.spread_n

    def predict_force(self, state, z_cmd, out_mean, out_spread) -> None:
        K = z_cmd.shape[0]
        d = self.A[self._fi] @ state + self.c[self._fi]
        out_mean[:K] = state[self._fi] + d + self.b[self._fi] * z_cmd
        out_spread[:K] = self.spread_n


class VaicamPlusOptimizer(ResidualOptimizer):
    """Algorithm 1 plus the spread term, the lookahead and the bleed settings (module doc).

    Args:
        cfg: the base optimizer configuration (alpha, beta, rho, grid, beta_mode, search).
        plus: the VAICAM+ section.
        predictor: the one-step :class:`ForcePredictor` (as for VAICAM).
        rollout: a :class:`DeltaStatePredictor`; required when ``plus.lookahead_steps > 1``.
        **kw: forwarded to :class:`ResidualOptimizer` (coarse_points, ...).

    Attributes read by the controller: ``bleed_rate_hz``, ``bleed_threshold``,
    ``bleed_max_m`` (see :meth:`shift_previous`).
    """

    def __init__(self, cfg: OptimizerConfig, plus: OptimizerPlusConfig,
                 predictor: ForcePredictor, *, rollout: DeltaStatePredictor | None = None,
                 **kw: Any) -> None:
        super().__init__(cfg, predictor, **kw)
        lam = float(plus.spread_weight)
        if not (math.isfinite(lam) and lam >= 0.0):
            raise ConfigError(f"optimizer_plus.spread_weight must be finite and >= 0, got {lam!r}")
        H = int(plus.lookahead_steps)
        if H < 1:
            raise ConfigError(f"optimizer_plus.lookahead_steps must be >= 1, got {H}")
        if H > 1 and rollout is None:
            raise ConfigError("optimizer_plus.lookahead_steps > 1 needs a full-state model "
                              "(rollout=, e.g. EnsembleRollout(model))")
        if plus.lookahead_weighting not in ("uniform", "terminal"):
            raise ConfigError("optimizer_plus.lookahead_weighting must be 'uniform' or "
                              f"'terminal', got {plus.lookahead_weighting!r}")
        self.plus = plus
        self._lam = lam
        self._H = H
        self._terminal = plus.lookahead_weighting == "terminal"
        self.rollout = rollout
        self.bleed_rate_hz = float(plus.bleed_rate_hz)
        self.bleed_threshold = float(plus.bleed_threshold)
        self.bleed_max_m = float(plus.bleed_max_m)
        n = self._n
        self._all = list(range(n))
        self._herr = np.empty(n)              # signed force error used by the search [N]
        self._aerr = np.empty(n)              # force term of the cost [N]
        if H > 1:
            ns = predictor.layout.n_state
            self._S = np.empty((n, ns))       # rolled states
            self._D = np.empty((n, ns))       # predicted deltas
            self._sp_roll = np.empty(n)
            self._fi = predictor.layout.force_index
            self._zi = predictor.layout.state_columns.index("z_m")

    def with_predictor(self, predictor: ForcePredictor) -> VaicamPlusOptimizer:
        """A new VAICAM+ optimizer with this one's settings on another ``predictor``."""
        return VaicamPlusOptimizer(self.cfg, self.plus, predictor, rollout=self.rollout,
                                   **self._search_kw)

    def shift_previous(self, delta_m: float) -> None:
        """Move ``r*(k-1)`` by ``delta_m`` (not snapped to the grid); ``x_c*(k-1)`` stays.

        Used by the bleed: the applied residual became ``r - b`` while ``x_f`` took ``b``.
        """
        r = self._r_prev + float(delta_m)
        self._r_prev = r
        i = round((r + self._rho_m) / self._cell_m)
        self._i_prev = min(max(int(i), 0), self._n - 1)

    # ------------------------------------------------------------ evaluation
    def _force_terms(self, k: int, state: np.ndarray, f_ref: float):
        """:meth:`ResidualOptimizer._force_terms` with the spread term and the lookahead:
        one step fills ``_mean``/``_spread``; with H > 1 the force term is the rolled
        ``_aerr`` and the signed error ``_herr``."""
        if self._H == 1:
            values, offset, abs_err, _ = super()._force_terms(k, state, f_ref)
        else:
            self._roll(k, state, f_ref)
            values, offset, abs_err = self._herr[:k].tolist(), 0.0, self._aerr[:k].tolist()
        lam = self._lam
        extra = [lam * s for s in self._spread[:k].tolist()] if lam != 0.0 else None
        return values, offset, abs_err, extra

    def _roll(self, k: int, state: np.ndarray, f_ref: float) -> None:
        """H-step rollout of ``z[:k]``: ``_mean``/``_spread`` of the first step, the mean
        (or terminal) signed and absolute force errors into ``_herr``/``_aerr``."""
        z = self._z[:k]
        S, D, sp = self._S[:k], self._D[:k], self._sp_roll
        fi = self._fi
        S[:] = state
        herr, aerr = self._herr[:k], self._aerr[:k]
        herr.fill(0.0)
        aerr.fill(0.0)
        H = self._H
        roll = self.rollout.predict_delta_state
        for j in range(H):
            roll(S, z, D, sp)
            np.add(S, D, out=S)
            if j == 0:
                np.copyto(self._mean[:k], S[:, fi])
                np.copyto(self._spread[:k], sp[:k])
            if not self._terminal or j == H - 1:
                e = D[:, 0]                            # scratch: D is rewritten next step
                np.subtract(S[:, fi], f_ref, out=e)
                np.add(herr, e, out=herr)
                np.abs(e, out=e)
                np.add(aerr, e, out=aerr)
        self.n_predictor_calls += H
        if not self._terminal:
            np.multiply(herr, 1.0 / H, out=herr)
            np.multiply(aerr, 1.0 / H, out=aerr)

    def _search_dense(self, state: np.ndarray, x_f: float, f_ref: float,
                      omega: np.ndarray) -> bool:
        """All N candidates through :meth:`_eval` (``omega`` is recomputed there)."""
        self._b_i = self._n
        self._b_cost = math.inf
        self._b_spread = math.nan
        kink_m = ((self._x_c_prev - x_f) if self._has_prev else 0.0) if self._setpoint_mode \
            else self._r_prev
        return self._eval(self._all, state, x_f, f_ref, kink_m)
