"""vaicam: learned force control on robot manipulators (VAICAM, ICINCO 2025)."""

__version__ = "0.1.0"
