"""Analytic force predictors: the "perfect model" stand-in and a broken one.

Both implement :class:`vaicam.ma.layouts.ForcePredictor`, so the residual
optimizer (:mod:`vaicam.control.optimizer`) can be exercised, tested and timed
without a trained model approximator.

Physics of the stand-in (docs/design.md sections 7, 8 and 17): in contact, the Cartesian
impedance controller pulls the tip towards the z setpoint ``z_cmd`` with the
stiffness ``K_d,z = 1700 N/m``. With the setpoint below the surface (z points up,
so pressing harder means a *lower* setpoint) the steady normal force is the
impedance equilibrium

    f_ss(z_cmd) = max(0, K_d,z * (z_surface - z_cmd))                      [N]

and the next-step (1 ms) force responds almost at once to the setpoint (measured
slope ~1.6 N/mm, close to K_d,z). :class:`SpringForcePredictor` models the
next-step force as a first-order step towards that equilibrium,

    f_hat(s_k, z_cmd) = f_z + gamma * (f_ss(z_cmd) - f_z),   0 < gamma <= 1,

which is the MA's ``f_hat = f_z + delta_f_hat(s_k, z_cmd)`` (eq. MA_transition_function)
with ``delta_f_hat = gamma * (f_ss - f_z)``. ``gamma = 1`` (the default) is the
one-step model ``f_next = f_ss(z_cmd)``: a fair analytic stand-in for a well-trained
MA and the "perfect model" of the tests.
"""

from __future__ import annotations

import math

import numpy as np

from vaicam.errors import ConfigError
from vaicam.ma.layouts import StateLayout, get_layout


def _resolve_layout(layout: StateLayout | str) -> StateLayout:
    return get_layout(layout) if isinstance(layout, str) else layout


class SpringForcePredictor:
    """First-order step towards the impedance equilibrium ``K (z_surface - z_cmd)``.

    Args:
        layout: State layout (or its name, ``"sma"``/``"dma"``); only the force
            entry ``state[layout.force_index]`` is read, and only when ``response < 1``.
        k_npm: Stiffness K_d,z of the impedance in z [N/m].
        z_surface_m: Setpoint at which the equilibrium force is zero (the surface) [m].
        response: gamma in ``f_hat = f_z + gamma (f_ss - f_z)``, in (0, 1]; 1 gives the
            one-step model ``f_hat = f_ss(z_cmd)``.
        spread_n: Constant value reported as the ensemble spread [N].

    Hot path: :meth:`predict_force` writes into the caller's buffers with ``out=``
    arguments and allocates no arrays.
    """

    def __init__(self, layout: StateLayout | str, k_npm: float = 1700.0,
                 z_surface_m: float = 0.0, *, response: float = 1.0,
                 spread_n: float = 0.0) -> None:
        if not (math.isfinite(k_npm) and k_npm > 0.0):
            raise ConfigError(f"SpringForcePredictor: k_npm must be finite and > 0, got {k_npm!r}")
        if not math.isfinite(z_surface_m):
            raise ConfigError(
                f"SpringForcePredictor: z_surface_m must be finite, got {z_surface_m!r}")
        if not (0.0 < response <= 1.0):
            raise ConfigError(f"SpringForcePredictor: response must be in (0, 1], got {response!r}")
        if not (math.isfinite(spread_n) and spread_n >= 0.0):
            raise ConfigError(
                f"SpringForcePredictor: spread_n must be finite and >= 0, got {spread_n!r}")
        self.layout = _resolve_layout(layout)
        self.k_npm = float(k_npm)
        self.z_surface_m = float(z_surface_m)
        self.response = float(response)
        self.spread_n = float(spread_n)
        self._force_index = self.layout.force_index

    def steady_force_n(self, z_cmd_m: float) -> float:
        """Impedance equilibrium force ``max(0, K (z_surface - z_cmd))`` [N]."""
        return max(0.0, self.k_npm * (self.z_surface_m - z_cmd_m))

    def z_cmd_for_force_m(self, f_n: float) -> float:
        """Setpoint whose equilibrium force is ``f_n`` (>= 0): ``z_surface - f / K`` [m]."""
        return self.z_surface_m - f_n / self.k_npm

    def predict_force(self, state: np.ndarray, z_cmd: np.ndarray,
                      out_mean: np.ndarray, out_spread: np.ndarray) -> None:
        """Fill ``out_mean[:K]`` with f_hat and ``out_spread[:K]`` with ``spread_n``.

        Args:
            state: (n_state,) current state in ``layout.state_columns`` order.
            z_cmd: (K,) candidate z setpoints [m].
            out_mean: (>=K,) receives f_hat [N].
            out_spread: (>=K,) receives the constant spread [N].
        """
        k = z_cmd.shape[0]
        mean = out_mean[:k]
        np.subtract(self.z_surface_m, z_cmd, out=mean)
        np.multiply(mean, self.k_npm, out=mean)
        np.maximum(mean, 0.0, out=mean)
        if self.response != 1.0:
            f_z = float(state[self._force_index])
            np.multiply(mean, self.response, out=mean)
            np.add(mean, (1.0 - self.response) * f_z, out=mean)
        out_spread[:k].fill(self.spread_n)


class GarbagePredictor:
    """A broken model: fills every prediction with a fixed (default NaN) value.

    Used to test the optimizer's fallback (``last_ok`` False, residual 0).

    Args:
        layout: State layout (or its name).
        mean_value: Value written as f_hat [N] (NaN, +-inf, or a finite constant).
        spread_value: Value written as the spread [N].
    """

    def __init__(self, layout: StateLayout | str, mean_value: float = math.nan,
                 spread_value: float = math.nan) -> None:
        self.layout = _resolve_layout(layout)
        self.mean_value = float(mean_value)
        self.spread_value = float(spread_value)

    def predict_force(self, state: np.ndarray, z_cmd: np.ndarray,
                      out_mean: np.ndarray, out_spread: np.ndarray) -> None:
        """Fill ``out_mean[:K]`` and ``out_spread[:K]`` with the fixed values."""
        k = z_cmd.shape[0]
        out_mean[:k].fill(self.mean_value)
        out_spread[:k].fill(self.spread_value)
