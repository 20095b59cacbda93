"""vaicam: learned force control on robot manipulators (VAICAM, ICINCO 2025).

The package face: the version, and -- when gymnasium is installed -- the
registration of the Gymnasium environment ``vaicam/ForceTracking-v0``
(:mod:`vaicam.ecosystem`, which imports neither MuJoCo nor torch). Modules of the
package import :mod:`vaicam.version`, never this face.
"""

from importlib.util import find_spec as _find_spec

from vaicam.version import __version__

__all__ = ["__version__"]

if _find_spec("gymnasium") is not None:  # registers vaicam/ForceTracking-v0
    import vaicam.ecosystem  # noqa: E402,F401
