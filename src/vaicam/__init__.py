"""vaicam: learned force control on robot manipulators (VAICAM, ICINCO 2025)."""

__version__ = "0.1.0"

from importlib.util import find_spec as _find_spec

if _find_spec("gymnasium") is not None:  # registers vaicam/ForceTracking-v0
    import vaicam.ecosystem  # noqa: E402,F401
