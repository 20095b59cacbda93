"""Residual optimizer of Algorithm 1 (eqs. optimization_problem, cost_function_optimizer, omega_k).

At every control step ``k`` the DFC gives the z setpoint ``x_f``; the optimizer picks
a residual ``r`` on a grid ``B_rho = {r_0 = -rho, ..., r_{N-1} = +rho}`` (N odd, so
``r = 0`` is a candidate), the commanded setpoint is ``x_c = x_f + r`` and

    r*(k) = argmin_{r in B_rho} L_k(r)                       (eq. optimization_problem)

    L_k(r) = | f_ref(k) - f_hat(s_k, x_f + r) | + Omega_k(r)  (eq. cost_function_optimizer)

    Omega_k(r) = alpha r^2 + beta | r - r*(k-1) |             (eq. omega_k, beta_mode 'residual')
    Omega_k(r) = alpha r^2 + beta | (x_f + r) - x_c*(k-1) |   (beta_mode 'setpoint')

with ``f_hat = f_z + delta_f_hat`` the model approximator's next-step normal force
[N], ``alpha`` [N/m^2], ``beta`` [N/m]. The paper writes ``||x_c||_alpha^2``; we read
``x_c`` in the regulariser as the residual relative to ``x_f`` (docs/design.md section 9).
'setpoint' is the ORACLE public code's variant: beta penalises the change of the
total setpoint ``x_c* = x_f + r*``, so a moving ``x_f`` moves the kink of the beta
term to ``x_c*(k-1) - x_f``. z points up; the predictor carries the physics (a lower
setpoint presses harder), the optimizer only minimises ``L``.

Search modes (``OptimizerConfig.search``):

- ``'dense'``: all N candidates in one batched predictor call (the reference).
- ``'coarse_to_fine'``: the same argmin over the same grid with far fewer model
  evaluations, using the cost's structure. ``|f_ref - f_hat|`` is close to piecewise
  linear in r with a kink at the root of ``h(r) = f_hat - f_ref`` (f_hat is roughly
  affine in the setpoint, slope ~ -1.6 N/mm, docs/design.md section 17), the beta term has
  its kink at ``r*(k-1)`` (or ``x_c*(k-1) - x_f``) and the alpha term is a tiny
  parabola. With a model slope far above ``beta``, the minimiser is at a grid point
  next to a kink or at ``+-rho``. The search therefore:

  1. evaluates a coarse, evenly spaced subset of the grid (both ends, ``r = 0``)
     plus the grid point(s) of the beta kink, in one batched call;
  2. refinement passes (one batched call each) over the gaps between evaluated
     points: for every sign change of ``h`` it evaluates the dense points
     ``floor(p) - 1 .. floor(p) + 2`` around the secant (regula falsi) root
     estimate ``p``; in a gap next to the best point without a sign change it looks
     for a kink of ``h`` itself (e.g. where the model predicts loss of contact) at
     the intersection of the lines through the neighbouring gaps; and it evaluates
     the best point's unevaluated grid neighbours (discrete descent). It stops when
     a pass has nothing to add (usually after the first), or after
     ``max_refine_passes``. With ``coarse_points = 3`` (the default: both ends,
     ``r = 0`` and the previous optimum's neighbours) a closed-loop step costs
     ~5-8 of 61 evaluations in ~1.1-2.3 calls; with 7 it was ~9-11 in the same
     number of calls, and the chosen residual was the same (``vaicam bench``).
     A cost with two roots of ``h`` inside one coarse gap would be missed by the
     sparser first pass; the agreement with the dense grid is what the bench
     measures on closed-loop episodes, and 'dense' stays the reference.

  All candidates are dense-grid points and ties break towards the lower index, as
  ``np.argmin`` does in 'dense' mode, so both modes give the same answer whenever
  the dense minimiser is among the evaluated points.

Fallback: if ``x_f``, ``f_ref``, any evaluated ``f_hat`` or the spread at the chosen
candidate is non-finite, ``step`` returns ``r = 0.0`` (the caller commands ``x_f``:
DFC alone for this step), sets ``last_ok`` False and leaves ``r*(k-1)`` /
``x_c*(k-1)`` unchanged, so the next successful step is regularised towards the last
trustworthy decision rather than to garbage.
"""

from __future__ import annotations

import math
import time

import numpy as np

from vaicam.config import OptimizerConfig
from vaicam.errors import ConfigError
from vaicam.jit import law, slots
from vaicam.ma.forward import predict_candidates
from vaicam.ma.layouts import ForcePredictor

#: coarse_to_fine looks for a kink of h between two coarse points only where the slopes
#: of the neighbouring segments differ by more than this fraction of their magnitudes.
KINK_REL_SLOPE_CHANGE = 0.25

#: The optimizer's vector ``O`` (float64): settings, the decision state ``r*(k-1)``,
#: ``x_c*(k-1)``, the last step's results, the current step's best and bookkeeping, then
#: per grid point (``n`` each) the grid, ``alpha r^2``, ``h`` and the cost ``L``. ``I`` (int64) holds, ``n``
#: each, the coarse pass, the stamps, the evaluated points and this pass's candidates.
OPT_O = slots("OPT_O", "n c0 rho alpha beta cell setpoint dense max_refine warm n_coarse "
                       "lam terms r_prev i_prev x_c_prev has_prev ok cost f_hat spread z_cmd "
                       "n_evals n_calls b_i b_cost b_mean b_spread sid npass x_f f_ref kink r "
                       "f_hat0 "
                       "n_ev n_cand grid")
I_COARSE, I_STAMP, I_EV, I_CAND = range(4)


@law
def opt_reset(O):
    """Forget the previous decision: ``r*(k-1) = 0`` and no ``x_c*(k-1)`` yet."""
    O[OPT_O.r_prev] = 0.0
    O[OPT_O.i_prev] = O[OPT_O.c0]
    O[OPT_O.x_c_prev] = math.nan
    O[OPT_O.has_prev] = 0.0
    O[OPT_O.ok] = 1.0
    O[OPT_O.cost] = math.nan
    O[OPT_O.f_hat] = math.nan
    O[OPT_O.spread] = math.nan
    O[OPT_O.z_cmd] = math.nan
    O[OPT_O.n_evals] = 0.0
    O[OPT_O.n_calls] = 0.0


@law(inline=True)
def _snap(O, r):
    """Grid index nearest ``r`` (half to even, as Python's ``round``), clipped."""
    n = int(O[OPT_O.n])
    i = int(np.rint((r + O[OPT_O.rho]) / O[OPT_O.cell]))
    return 0 if i < 0 else (n - 1 if i > n - 1 else i)


@law
def opt_set_previous(O, r_prev, x_c_prev, has_x):
    """The previous decision ``r*(k-1)`` (snapped to the grid) and, with ``has_x``,
    ``x_c*(k-1)``; False (nothing set) where a value is not finite."""
    if not math.isfinite(r_prev) or (has_x and not math.isfinite(x_c_prev)):
        return False
    i = _snap(O, r_prev)
    O[OPT_O.i_prev] = i
    O[OPT_O.r_prev] = O[OPT_O.grid + i]
    if has_x:
        O[OPT_O.x_c_prev] = x_c_prev
        O[OPT_O.has_prev] = 1.0
    else:
        O[OPT_O.x_c_prev] = math.nan
        O[OPT_O.has_prev] = 0.0
    return True


@law
def opt_shift_previous(O, delta):
    """Move ``r*(k-1)`` by ``delta`` (off the grid; its grid index follows; ``x_c*(k-1)``
    stays): VAICAM+'s bleed."""
    r = O[OPT_O.r_prev] + delta
    O[OPT_O.r_prev] = r
    O[OPT_O.i_prev] = _snap(O, r)


@law(inline=True)
def _fallback(O, x_f):
    O[OPT_O.ok] = 0.0
    O[OPT_O.cost] = math.nan
    O[OPT_O.f_hat] = math.nan
    O[OPT_O.f_hat0] = math.nan
    O[OPT_O.spread] = math.nan
    O[OPT_O.z_cmd] = x_f
    O[OPT_O.r] = 0.0
    return 0


@law
def _isort(a, o, m):
    """Insertion sort of the ints ``a[o:o+m]`` (ascending, in place)."""
    for i in range(o + 1, o + m):
        v = a[i]
        j = i - 1
        while j >= o and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v


@law(inline=True)
def _setpoints(O, I, z):
    n = int(O[OPT_O.n])
    c = I_CAND * n
    x_f = O[OPT_O.x_f]
    for j in range(int(O[OPT_O.n_cand])):
        z[j] = O[OPT_O.grid + I[c + j]] + x_f


@law
def opt_begin(O, I, z, x_f, f_ref):
    """Algorithm 1's step up to the first model call: the candidates' setpoints into
    ``z``; returns their count (0: the step fell back already, r = 0)."""
    n = int(O[OPT_O.n])
    O[OPT_O.n_evals] = 0.0
    O[OPT_O.n_calls] = 0.0
    O[OPT_O.f_hat0] = math.nan
    if not (math.isfinite(x_f) and math.isfinite(f_ref)):
        return _fallback(O, x_f)
    if O[OPT_O.setpoint] != 0.0:
        kink = (O[OPT_O.x_c_prev] - x_f) if O[OPT_O.has_prev] != 0.0 else 0.0
    else:
        kink = O[OPT_O.r_prev]
    O[OPT_O.x_f] = x_f
    O[OPT_O.f_ref] = f_ref
    O[OPT_O.kink] = kink
    sid = O[OPT_O.sid] + 1.0
    O[OPT_O.sid] = sid
    O[OPT_O.b_i] = n
    O[OPT_O.b_cost] = math.inf
    O[OPT_O.b_mean] = math.nan
    O[OPT_O.b_spread] = math.nan
    O[OPT_O.npass] = 0.0
    st = I_STAMP * n
    ev = I_EV * n
    c = I_CAND * n
    if O[OPT_O.dense] != 0.0:
        for i in range(n):
            I[c + i] = i
            I[ev + i] = i
        O[OPT_O.n_cand] = n
        O[OPT_O.n_ev] = n
        _setpoints(O, I, z)
        return n
    m = int(O[OPT_O.n_coarse])
    for j in range(m):
        i = I[j]
        I[ev + j] = i
        I[st + i] = sid
    w = int(O[OPT_O.warm])
    lo = n
    hi = -1
    if O[OPT_O.setpoint] == 0.0:
        # the grid point nearest r*(k-1) (the kink itself: costs use the exact r*(k-1);
        # with warm_start its neighbours bracket an off-grid kink too)
        lo = int(O[OPT_O.i_prev])
        hi = lo
    else:
        p = (kink + O[OPT_O.rho]) / O[OPT_O.cell]   # fractional grid index of the kink
        if -1.0 < p < n:
            lo = math.floor(p)
            hi = lo + 1 if p > lo else lo
    if lo <= hi:
        a = lo - w
        b = hi + w
        for i in range(a if a > 0 else 0, (b if b < n - 1 else n - 1) + 1):
            if I[st + i] != sid:
                I[st + i] = sid
                I[ev + m] = i
                m += 1
        _isort(I, ev, m)
    O[OPT_O.n_ev] = m
    for j in range(m):                       # pass 1's candidates = ev
        I[c + j] = I[ev + j]
    O[OPT_O.n_cand] = m
    _setpoints(O, I, z)
    return m


@law
def opt_eval(O, I, mean, spread, herr, aerr):
    """The cost of this pass's candidates (after the model call) and the step's best
    (ties to the lower grid index, as ``np.argmin``); False when a cost is not finite.

    ``L = |h| + (alpha r^2 + beta |r - kink|) (+ lam sigma)``, ``h = f_hat - f_ref``;
    with ``O[terms]`` the force terms come from ``herr`` (signed, what the search
    brackets roots of) and ``aerr`` (the term in the cost) instead (a horizon)."""
    n = int(O[OPT_O.n])
    c = I_CAND * n
    g = OPT_O.grid
    ar2 = g + n
    hv = g + 2 * n
    f_ref = O[OPT_O.f_ref]
    kink = O[OPT_O.kink]
    beta = O[OPT_O.beta]
    lam = O[OPT_O.lam]
    c0 = int(O[OPT_O.c0])
    custom = O[OPT_O.terms] != 0.0
    b_cost = O[OPT_O.b_cost]
    b_i = O[OPT_O.b_i]
    b_j = -1
    total = 0.0
    for j in range(int(O[OPT_O.n_cand])):
        i = I[c + j]
        if custom:
            h = herr[j]
            a = aerr[j]
        else:
            h = mean[j] - f_ref
            a = abs(h)
        O[hv + i] = h
        cost = a + (O[ar2 + i] + beta * abs(O[g + i] - kink))
        if lam != 0.0:
            cost += lam * spread[j]
        O[hv + n + i] = cost
        if i == c0:                          # r = 0 (always a candidate of the first pass)
            O[OPT_O.f_hat0] = mean[j]
        total += cost
        if cost < b_cost or (cost == b_cost and i < b_i):
            b_cost = cost
            b_i = i
            b_j = j
    if not math.isfinite(total):
        return False
    if b_j >= 0:
        O[OPT_O.b_i] = b_i
        O[OPT_O.b_cost] = b_cost
        O[OPT_O.b_mean] = mean[b_j]
        O[OPT_O.b_spread] = spread[b_j]
    return True


@law(inline=True)
def _window(O, I, p, sid, k):
    """Queue the unstamped grid points ``floor(p) - 1 .. floor(p) + 2`` (p >= 0) as
    candidates from ``k`` on; returns the new count."""
    n = int(O[OPT_O.n])
    st = I_STAMP * n
    c = I_CAND * n
    f = int(p)
    a = f - 1
    b = f + 2
    for i in range(a if a > 0 else 0, (b if b < n - 1 else n - 1) + 1):
        if I[st + i] != sid:
            I[st + i] = sid
            I[c + k] = i
            k += 1
    return k


@law
def opt_plan(O, I):
    """One refinement pass of 'coarse_to_fine': for every sign change of ``h`` between two
    evaluated points the dense points around the secant root, a kink of ``h`` next to the
    best (where the lines through the neighbouring gaps meet), the best's unevaluated
    neighbours (discrete descent); returns the count (0: done)."""
    n = int(O[OPT_O.n])
    st = I_STAMP * n
    ev = I_EV * n
    c = I_CAND * n
    hv = OPT_O.grid + 2 * n
    sid = O[OPT_O.sid]
    b = int(O[OPT_O.b_i])
    m = int(O[OPT_O.n_ev])
    k = 0
    b_at_root = False
    for j in range(m - 1):
        ia = I[ev + j]
        ib = I[ev + j + 1]
        d = ib - ia
        if d < 2:
            continue
        ha = O[hv + ia]
        hb = O[hv + ib]
        if ha * hb < 0.0:
            # root of h = f_hat - f_ref: secant (regula falsi) estimate
            k = _window(O, I, ia + d * ha / (ha - hb), sid, k)
            if b == ia or b == ib:
                b_at_root = True
        elif (b == ia or b == ib) and 0 < j < m - 2:
            # a kink of h itself next to the best (e.g. where contact is lost): the lines
            # through the neighbouring segments meet at x* = i_a + d (s - s_r) / (s_l - s_r)
            i0 = I[ev + j - 1]
            i3 = I[ev + j + 2]
            s_l = (ha - O[hv + i0]) / (ia - i0)
            s_r = (O[hv + i3] - hb) / (i3 - ib)
            ds = s_l - s_r
            if abs(ds) > KINK_REL_SLOPE_CHANGE * (abs(s_l) + abs(s_r)):
                t = ((hb - ha) / d - s_r) / ds
                if 0.0 < t < 1.0:
                    k = _window(O, I, ia + d * t, sid, k)
    if not b_at_root:
        # discrete descent: the best must have both grid neighbours evaluated
        for i in (b - 1, b + 1):
            if 0 <= i < n and I[st + i] != sid:
                I[st + i] = sid
                I[c + k] = i
                k += 1
    if k:
        _isort(I, c, k)
    O[OPT_O.n_cand] = k
    return k


@law
def opt_finish(O, ok):
    """The end of the step: the decision state and the results (``O[r]`` the residual)."""
    x_f = O[OPT_O.x_f]
    if not ok or not math.isfinite(O[OPT_O.b_spread]):
        return _fallback(O, x_f)
    b = int(O[OPT_O.b_i])
    r = O[OPT_O.grid + b]
    O[OPT_O.r_prev] = r
    O[OPT_O.i_prev] = b
    O[OPT_O.x_c_prev] = x_f + r
    O[OPT_O.has_prev] = 1.0
    O[OPT_O.ok] = 1.0
    O[OPT_O.cost] = O[OPT_O.b_cost]
    O[OPT_O.f_hat] = O[OPT_O.b_mean]
    O[OPT_O.spread] = O[OPT_O.b_spread]
    O[OPT_O.z_cmd] = x_f + r
    O[OPT_O.r] = r
    return 0


@law
def opt_next(O, I, mean, spread, herr, aerr, z):
    """After the model filled ``mean`` / ``spread`` (and ``herr`` / ``aerr``) for ``z[:k]``:
    evaluate, plan the next pass (its setpoints into ``z``) and return its count, or
    finish the step and return 0 (then ``O[r]``, ``O[ok]``, ...)."""
    n = int(O[OPT_O.n])
    O[OPT_O.n_calls] += 1.0
    k = int(O[OPT_O.n_cand])
    O[OPT_O.n_evals] += k
    if not opt_eval(O, I, mean, spread, herr, aerr):
        return opt_finish(O, False)
    if O[OPT_O.dense] != 0.0:
        return opt_finish(O, True)
    if O[OPT_O.npass] > 0.0:                 # a refinement pass: ev += fine; ev.sort()
        ev = I_EV * n
        m = int(O[OPT_O.n_ev])
        for j in range(k):
            I[ev + m + j] = I[I_CAND * n + j]
        m += k
        _isort(I, ev, m)
        O[OPT_O.n_ev] = m
    if O[OPT_O.npass] >= O[OPT_O.max_refine]:
        return opt_finish(O, True)
    O[OPT_O.npass] += 1.0
    k = opt_plan(O, I)
    if k == 0:
        return opt_finish(O, True)
    _setpoints(O, I, z)
    return k


@law
def opt_run(O, I, z, mean, spread, herr, aerr, EI, EW, EM, X, state, reference, x_f, f_ref):
    """Algorithm 1's whole step with the trained ensemble as the model: :func:`opt_begin`,
    then the compiled forward (:func:`~vaicam.ma.forward.predict_candidates`) and
    :func:`opt_next` until done; returns r (``O`` holds the results)."""
    k = opt_begin(O, I, z, x_f, f_ref)
    while k > 0:
        predict_candidates(EI, EW, EM, X, state, z, k, reference, mean, spread)
        k = opt_next(O, I, mean, spread, herr, aerr, z)
    return O[OPT_O.r]


def _opt_property(name: str, kind=float):
    i = getattr(OPT_O, name)
    return property(lambda self: kind(self.O[i]))


class ResidualOptimizer:
    """Grid search of eq. optimization_problem with explicit state ``r*(k-1)``, ``x_c*(k-1)``.

    Args:
        cfg: alpha [N/m^2], beta [N/m], rho_m [m], grid_points (odd), beta_mode, search.
        predictor: Any :class:`~vaicam.ma.layouts.ForcePredictor` able to take up to
            ``cfg.grid_points`` candidates per call.
        coarse_points: Size of the evenly spaced first pass of 'coarse_to_fine'
            (>= 3; both ends and ``r = 0`` are always included); None = ``cfg.coarse_points``.
        max_refine_passes: Bound on the refinement calls of 'coarse_to_fine' per step.
        warm_start: 'coarse_to_fine' also evaluates the beta kink's grid neighbours in
            the first pass (closed loop: usually one predictor call per step).

    Attributes (after each :meth:`step`):
        last_ok: False if the step fell back (non-finite input or prediction).
        last_cost: ``L_k(r*)`` [N] (NaN on fallback).
        last_f_hat_n: Predicted next-step force at the chosen candidate [N].
        last_spread_n: Predictor spread at the chosen candidate [N].
        last_z_cmd_m: Chosen setpoint ``x_f + r*`` [m] (``x_f`` on fallback).
        n_evals: Candidates evaluated by the predictor in this step.
        n_predictor_calls: Predictor calls in this step.

    The search is the laws :func:`opt_begin` / :func:`opt_next` of this module on the
    vectors :attr:`O` and :attr:`I`; between them the predictor is asked for the
    candidates' predictions (:meth:`_evaluate`). With the trained ensemble the whole step
    is one law (:func:`opt_run`, the compiled forward between the passes).
    """

    #: extra cost terms of a subclass (VAICAM+: the spread weight, set in __init__)
    _lam = 0.0
    #: whether :meth:`_evaluate` is the plain model call (a period law may then run the
    #: whole step, :func:`opt_run`); a subclass with its own evaluation sets it False
    fusable = True

    def __init__(self, cfg: OptimizerConfig, predictor: ForcePredictor, *,
                 coarse_points: int | None = None, max_refine_passes: int = 5,
                 warm_start: bool = True) -> None:
        n = int(cfg.grid_points)
        if n < 3 or n % 2 == 0:
            raise ConfigError(f"optimizer.grid_points must be odd and >= 3, got {n}")
        if not (math.isfinite(cfg.rho_m) and cfg.rho_m > 0.0):
            raise ConfigError(f"optimizer.rho_m must be finite and > 0, got {cfg.rho_m!r}")
        for name in ("alpha", "beta"):
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"optimizer.{name} must be finite and >= 0, got {v!r}")
        if cfg.beta_mode not in ("residual", "setpoint"):
            raise ConfigError(f"optimizer.beta_mode must be 'residual' or 'setpoint', "
                              f"got {cfg.beta_mode!r}")
        if cfg.search not in ("dense", "coarse_to_fine"):
            raise ConfigError(f"optimizer.search must be 'dense' or 'coarse_to_fine', "
                              f"got {cfg.search!r}")
        if coarse_points is None:
            coarse_points = int(getattr(cfg, "coarse_points", 3))
        if coarse_points < 3:
            raise ConfigError(f"coarse_points must be >= 3, got {coarse_points}")
        if max_refine_passes < 0:
            raise ConfigError(f"max_refine_passes must be >= 0, got {max_refine_passes}")
        if not callable(getattr(predictor, "predict_force", None)):
            raise TypeError("predictor must implement ForcePredictor.predict_force")

        self.cfg = cfg
        self.predictor = predictor
        self._predict = predictor.predict_force
        self._search_kw = {"coarse_points": coarse_points, "max_refine_passes": max_refine_passes,
                           "warm_start": warm_start}
        self._n = n
        self._rho_m = float(cfg.rho_m)
        self._setpoint_mode = cfg.beta_mode == "setpoint"
        self._dense = cfg.search == "dense"
        self.O = O = np.zeros(OPT_O.N + 4 * n)
        self.I = np.zeros(4 * n, dtype=np.int64)
        O[OPT_O.n] = n
        O[OPT_O.c0] = (n - 1) // 2
        O[OPT_O.rho] = self._rho_m
        O[OPT_O.alpha] = float(cfg.alpha)
        O[OPT_O.beta] = float(cfg.beta)
        O[OPT_O.cell] = 2.0 * self._rho_m / (n - 1)
        O[OPT_O.setpoint] = 1.0 if self._setpoint_mode else 0.0
        O[OPT_O.dense] = 1.0 if self._dense else 0.0
        O[OPT_O.max_refine] = int(max_refine_passes)
        O[OPT_O.warm] = 1.0 if warm_start else 0.0
        # Candidate grid B_rho: exact ends +-rho and exact 0 at the centre.
        grid = np.linspace(-self._rho_m, self._rho_m, n)
        grid[(n - 1) // 2] = 0.0
        O[OPT_O.grid:OPT_O.grid + n] = grid
        O[OPT_O.grid + n:OPT_O.grid + 2 * n] = float(cfg.alpha) * grid * grid   # alpha r^2
        coarse = {int(i) for i in np.round(np.linspace(0, n - 1, min(coarse_points, n)))}
        coarse.add((n - 1) // 2)
        coarse_list = sorted(coarse)
        O[OPT_O.n_coarse] = len(coarse_list)
        self.I[:len(coarse_list)] = coarse_list
        # Per-step buffers (one slot per grid point is the most any pass needs).
        self._z = np.empty(n)                     # candidate setpoints [m]
        self._mean = np.empty(n)                  # f_hat [N]
        self._spread = np.empty(n)                # predictor spread [N]
        self._herr = np.zeros(n)                  # custom force terms (a horizon)
        self._aerr = np.zeros(n)
        self._fast = None                         # the compiled step (see _bind_fast)
        self.reset()

    # ------------------------------------------------------------------ state
    def with_predictor(self, predictor: ForcePredictor) -> ResidualOptimizer:
        """A new optimizer with this one's settings on another ``predictor`` (e.g. a
        fault-injecting wrapper of this one's); subclasses keep their own settings."""
        return ResidualOptimizer(self.cfg, predictor, **self._search_kw)

    def reset(self) -> None:
        """Forget the previous decision: ``r*(k-1) = 0`` and no ``x_c*(k-1)`` yet.

        In 'setpoint' mode the first step after a reset uses ``x_c*(k-1) = x_f``,
        i.e. the beta kink at ``r = 0``, exactly like 'residual' mode.
        """
        opt_reset(self.O)

    def set_previous(self, r_prev_m: float, x_c_prev_m: float | None = None) -> None:
        """Set the previous decision (warm start, e.g. when the optimizer takes over).

        Args:
            r_prev_m: ``r*(k-1)`` [m]; snapped to the nearest grid point (clipped to
                ``[-rho, rho]``), as every residual the optimizer itself chooses is one.
            x_c_prev_m: ``x_c*(k-1)`` [m] for 'setpoint' mode; None = none yet (the
                next step then uses ``x_c*(k-1) = x_f``).
        """
        if not math.isfinite(r_prev_m):
            raise ValueError(f"r_prev_m must be finite, got {r_prev_m!r}")
        if x_c_prev_m is not None and not math.isfinite(x_c_prev_m):
            raise ValueError(f"x_c_prev_m must be finite, got {x_c_prev_m!r}")
        has = x_c_prev_m is not None
        opt_set_previous(self.O, float(r_prev_m), float(x_c_prev_m) if has else 0.0, has)

    def shift_previous(self, delta_m: float) -> None:
        """Move ``r*(k-1)`` by ``delta_m`` (not snapped to the grid); ``x_c*(k-1)`` stays."""
        opt_shift_previous(self.O, float(delta_m))

    def take_previous(self, other: ResidualOptimizer) -> None:
        """Adopt ``other``'s previous decision exactly (``r*(k-1)`` as it is, also off the
        grid, its grid point and ``x_c*(k-1)``): a twin with other settings then answers
        the same question at the next :meth:`step` (``vaicam bench --argmin``)."""
        for f in ("r_prev", "i_prev", "x_c_prev", "has_prev"):
            self.O[getattr(OPT_O, f)] = other.O[getattr(OPT_O, f)]

    last_ok = _opt_property("ok", bool)
    last_cost = _opt_property("cost")
    last_f_hat_n = _opt_property("f_hat")
    #: Predicted next-step force at ``r = 0`` (the DFC setpoint) [N], NaN on fallback.
    last_f_hat0_n = _opt_property("f_hat0")
    last_spread_n = _opt_property("spread")
    last_z_cmd_m = _opt_property("z_cmd")
    n_evals = _opt_property("n_evals", int)
    n_predictor_calls = _opt_property("n_calls", int)
    #: Grid index of ``r*(k-1)``: of the last successful step's residual (or of the
    #: grid point nearest a residual set or shifted since).
    last_index = _opt_property("i_prev", int)
    #: ``r*(k-1)``: the last successfully chosen residual [m] (0 after reset).
    r_prev_m = _opt_property("r_prev")
    #: ``x_c*(k-1) = x_f + r*`` of the last successful step [m] (NaN after reset).
    x_c_prev_m = _opt_property("x_c_prev")

    @property
    def grid_m(self) -> np.ndarray:
        """The candidate residuals ``B_rho`` [m] (read-only view)."""
        v = self.O[OPT_O.grid:OPT_O.grid + self._n].view()
        v.flags.writeable = False
        return v

    @property
    def costs(self) -> np.ndarray:
        """``L_k`` of every grid point evaluated in the last step (the others stale) [N]."""
        return self.O[OPT_O.grid + 3 * self._n:OPT_O.grid + 4 * self._n]

    # ------------------------------------------------------------------- step
    def step(self, state: np.ndarray, x_f: float, f_ref: float) -> float:
        """Solve eq. optimization_problem for this control step.

        Args:
            state: (n_state,) current state ``s_k`` in the predictor's layout (SI).
            x_f: DFC setpoint ``x_f(k)`` in z [m].
            f_ref: Force reference ``f_r(k)`` [N].

        Returns:
            The residual ``r*`` [m], a grid point in ``[-rho, rho]``; ``0.0`` on fallback
            (see ``last_ok``). Command ``x_c = x_f + r*``.
        """
        O, I, z = self.O, self.I, self._z
        k = opt_begin(O, I, z, float(x_f), float(f_ref))
        while k > 0:
            self._evaluate(k, state, float(f_ref))
            k = opt_next(O, I, self._mean, self._spread, self._herr, self._aerr, z)
        return float(O[OPT_O.r])

    def _evaluate(self, k: int, state: np.ndarray, f_ref: float) -> None:
        """The predictions of the candidates ``_z[:k]`` into ``_mean`` / ``_spread``
        (subclasses: the custom force terms ``_herr`` / ``_aerr`` too)."""
        self._predict(state, self._z[:k], self._mean, self._spread)


def time_step(opt: ResidualOptimizer, n: int = 2000, *, state: np.ndarray | None = None,
              x_f_m: float | None = None, f_ref_n: float = 10.0, f_amp_n: float = 2.0) -> dict:
    """Time :meth:`ResidualOptimizer.step` over ``n`` steps with a moving force reference.

    The optimizer is reset first; ``f_ref`` follows ``f_ref_n + f_amp_n sin(2 pi k / 500)``
    so that the search has to move (closed-loop-like: the optimum drifts slowly).
    ``state`` defaults to zeros with ``f_z = f_ref_n``; ``x_f_m`` defaults to the
    predictor's ``z_cmd_for_force_m(f_ref_n)`` where it has one (the analytic model),
    else 0.0; choose it so that ``f_ref`` is reachable within ``x_f +- rho``.

    Returns:
        ``{"p50_us", "p99_us", "mean_us", "mean_n_evals", "mean_n_predictor_calls"}``
        (per step).
    """
    if x_f_m is None:
        inverse = getattr(opt.predictor, "z_cmd_for_force_m", None)
        x_f_m = float(inverse(f_ref_n)) if callable(inverse) else 0.0
    if state is None:
        state = np.zeros(opt.predictor.layout.n_state)
        state[opt.predictor.layout.force_index] = f_ref_n
    f_ref = (f_ref_n + f_amp_n * np.sin(2.0 * np.pi * np.arange(n) / 500.0)).tolist()
    t_ns = np.empty(n, dtype=np.int64)
    evals = 0
    calls = 0
    opt.reset()
    clock = time.perf_counter_ns
    step = opt.step
    for k in range(n):
        t0 = clock()
        step(state, x_f_m, f_ref[k])
        t_ns[k] = clock() - t0
        evals += opt.n_evals
        calls += opt.n_predictor_calls
    t_us = t_ns / 1e3
    return {"p50_us": float(np.percentile(t_us, 50)), "p99_us": float(np.percentile(t_us, 99)),
            "mean_us": float(t_us.mean()), "mean_n_evals": evals / n,
            "mean_n_predictor_calls": calls / n}
