"""The closed loop in simulation: one episode, its record and metrics, faults, datasets.

==================  ===============================================================
``episode``         :func:`run_episode`: plant + control cycle + phase clock, one episode
``log``             the per-step record (the columns of ``episode.parquet``)
``metrics``         what an episode is scored by; the column digest
``faults``          fault specs and the per-step injector
``plans``           a protocol plan as an episode (``episode_config``, ``run_plan``)
``collect``         a protocol's plans as a dataset on disk (``vaicam collect``)
``lockstep``        several episodes in one process sharing each model call
==================  ===============================================================

This package imports nothing at import time (importing a submodule does not pull
in MuJoCo through this face).
"""
