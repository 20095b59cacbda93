"""Small dense linear algebra for the control hot path, without per-call allocation.

MuJoCo's ``mju_cholFactor`` / ``mju_cholSolve`` work in place on preallocated
arrays (about 3x faster than ``numpy.linalg.solve`` on 6x6, and allocation-free).
They are pure math routines (no simulation state), so a real-robot bridge can
use them too; without the ``mujoco`` package numpy is used instead.
"""

from __future__ import annotations

import numpy as np

try:  # pragma: no cover - mujoco is a core dependency, the fallback is for bridges
    import mujoco as _mj
except ImportError:  # pragma: no cover
    _mj = None


def spd_solve(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Solve ``a x = b`` for symmetric positive-definite ``a``; ``a`` is overwritten."""
    if _mj is not None:
        _mj.mju_cholFactor(a, 1e-12)
        _mj.mju_cholSolve(out, a, b)
    else:  # pragma: no cover
        out[:] = np.linalg.solve(a, b)
    return out
