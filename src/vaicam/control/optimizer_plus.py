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
   (``s_{j+1} = s_j + delta_s_hat(s_j, x_f + r)``; for the Markov layouts, whose action
   is the increment against the command of the step before, the increment is
   ``x_f + r - z_cmd(k-1)`` at the first step and 0 after, and the history entries of
   the rolled state are set exactly: the increment just applied and the force change
   just predicted); the force term is the mean over
   ``j = 1..H`` of ``|f_ref - f_hat_j|`` ('uniform') or ``|f_ref - f_hat_H|``
   ('terminal'), with ``f_ref`` held (the optimizer only knows the present
   reference). Needs a :class:`DeltaStatePredictor` (``rollout=``), e.g.
   :class:`EnsembleRollout` built from the trained ensemble's weights.
   ``last_f_hat_n`` / ``last_spread_n`` stay the one-step prediction at the chosen
   candidate (what the supervisor checks).

With all three off (``spread_weight = 0``, ``bleed_rate_hz = 0``, ``lookahead_steps = 1``)
the optimizer is ``ResidualOptimizer`` itself (the same laws; the tests check the
episodes bit for bit).

Search: 'coarse_to_fine' keeps the base refinement (sign changes of the signed
force error, kinks, discrete descent on the full cost); with the spread term the
cost is no longer piecewise linear, so the search can miss the dense argmin by a
few cells more often than VAICAM's (measured in ``docs/vaicam_plus.md``). 'dense'
evaluates all N candidates through the same per-candidate code path.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from vaicam.config import OptimizerConfig, OptimizerPlusConfig
from vaicam.control.optimizer import OPT_O, ResidualOptimizer
from vaicam.errors import ConfigError
from vaicam.ma.forward import EnsembleRolloutForward
from vaicam.ma.layouts import ForcePredictor, StateLayout


class DeltaStatePredictor(Protocol):
    """Full-state one-step model for the lookahead (per-candidate states)."""

    layout: StateLayout

    def predict_delta_state(self, states: np.ndarray, z_cmd: np.ndarray,
                            out_delta: np.ndarray, out_spread_f: np.ndarray) -> None:
        """``out_delta[:K] = mean_m delta_s_m(states[k], z_cmd[k])`` (K, n_state) and
        ``out_spread_f[:K]`` = the members' std of delta f_z [N]; ``states`` is (K, n_state)."""
        ...


#: The lookahead's one-step model from a trained ensemble: the compiled forward law with a
#: state per row (:class:`vaicam.ma.forward.EnsembleRolloutForward`).
EnsembleRollout = EnsembleRolloutForward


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
    ``bleed_max_m`` (the bleed moves ``r*(k-1)`` with :meth:`shift_previous`).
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
        self.O[OPT_O.lam] = lam
        self._H = H
        self.fusable = H == 1         # the spread term is the law's; the rollout is Python
        self._terminal = plus.lookahead_weighting == "terminal"
        self.rollout = rollout
        self.bleed_rate_hz = float(plus.bleed_rate_hz)
        self.bleed_threshold = float(plus.bleed_threshold)
        self.bleed_max_m = float(plus.bleed_max_m)
        n = self._n
        if H > 1:
            self.O[OPT_O.terms] = 1.0
            ns = predictor.layout.n_state
            self._S = np.empty((n, ns))       # rolled states
            self._D = np.empty((n, ns))       # predicted deltas
            self._sp_roll = np.empty(n)
            self._fi = predictor.layout.force_index
            lay = predictor.layout
            cols = lay.state_columns
            # Markov layouts (issue 23): the action is the increment against the command
            # of the step before; the history entries are rolled exactly (below)
            self._inc = lay.increment
            self._dzp = cols.index("dz_cmd_prev_m") if "dz_cmd_prev_m" in cols else -1
            self._dfp = cols.index("df_prev_n") if "df_prev_n" in cols else -1
            self._zero = np.zeros(n)

    def with_predictor(self, predictor: ForcePredictor) -> VaicamPlusOptimizer:
        """A new VAICAM+ optimizer with this one's settings on another ``predictor``."""
        return VaicamPlusOptimizer(self.cfg, self.plus, predictor, rollout=self.rollout,
                                   **self._search_kw)

    # ------------------------------------------------------------ evaluation
    def _evaluate(self, k: int, state: np.ndarray, f_ref: float) -> None:
        """One step fills ``_mean`` / ``_spread`` (the spread term is the law's
        ``lam sigma``); with H > 1 the rolled signed and absolute force errors."""
        if self._H == 1:
            self._predict(state, self._z[:k], self._mean, self._spread)
        else:
            self._roll(k, state, f_ref)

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
        inc = self._inc
        ref = float(getattr(self.predictor, "reference_m", 0.0)) if inc else 0.0
        saved = getattr(self.rollout, "reference_m", 0.0)
        for j in range(H):
            if inc:
                # the candidate is held: its increment is z - ref at the first step, 0 after
                self.rollout.reference_m = ref if j == 0 else 0.0
                roll(S, z if j == 0 else self._zero[:k], D, sp)
            else:
                roll(S, z, D, sp)
            np.add(S, D, out=S)
            if inc:
                # the history of the next step is known exactly: the increment just
                # applied and the force change just predicted
                if self._dzp >= 0:
                    if j == 0:
                        np.subtract(z, ref, out=S[:, self._dzp])
                    else:
                        S[:, self._dzp] = 0.0
                if self._dfp >= 0:
                    np.copyto(S[:, self._dfp], D[:, fi])
                if j == H - 1:
                    self.rollout.reference_m = saved
            if j == 0:
                np.copyto(self._mean[:k], S[:, fi])
                np.copyto(self._spread[:k], sp[:k])
            if not self._terminal or j == H - 1:
                e = D[:, 0]                            # scratch: D is rewritten next step
                np.subtract(S[:, fi], f_ref, out=e)
                np.add(herr, e, out=herr)
                np.abs(e, out=e)
                np.add(aerr, e, out=aerr)
        self.O[OPT_O.n_calls] += H - 1        # the law counts one call per evaluation
        if not self._terminal:
            np.multiply(herr, 1.0 / H, out=herr)
            np.multiply(aerr, 1.0 / H, out=aerr)
