"""Behaviour digests: the same bits compiled or not, and on every CPU (``vaicam digests``).

Every controller of :mod:`vaicam.registry` runs short nominal and faulted episodes, and
the learned ones every fault kind of :mod:`vaicam.rollout.faults` and the features
beside the paper's form (the encoder model, surfaces that vary along the path, the
horizon, the lookahead, a plug-in); each episode is summarised by the SHA-256 of its
columns (:func:`vaicam.rollout.metrics.columns_digest`) and its deterministic metrics.

The models are drawn by numpy from a seed (:func:`vaicam.ma.seeded.seeded_model`, a few thousand
float32 weights), not trained, so the digests depend on nothing a CPU computes
differently (torch's training does, in the last bits): the same cases give the same
digests compiled and uncompiled (``VAICAM_CYCLE=reference``), through one law call per
period or the laws one by one, and on any x86-64 CPU. ``tests/data/digests.json``
records them; a change of a digest is a deliberate act (a changed law): regenerate the
file with ``vaicam digests --out tests/data/digests.json`` and say why in the commit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vaicam.config import default_config, from_dict
from vaicam.errors import ConfigError
from vaicam.io import atomic_write_json
from vaicam.ma.layouts import LAYOUTS
from vaicam.ma.seeded import seeded_model
from vaicam.registry import CONTROLLERS

#: The short episode of every case (an approach of 0.1 s, a 0.05 s settle, a 5 cm line).
EPISODE = {"speed_mps": 0.2, "length_m": 0.05, "seed": 3, "force_mean_n": 12.0,
           "force_amp_n": 3.0, "force_freq_hz": 2.0}
BASE = {"episode": EPISODE, "dfc": {"settle_s": 0.05, "approach_height_m": 0.0005}}
#: The faults of a controller's "faulted" case, and each kind's own case (start 0.05 s
#: into the line; the episode-level kinds act from the start).
FAULTED = ("dropout:start=0.05,steps=20", "spike:start=0.1,value=30",
           "nan_model:start=0.15,steps=20")
FAULT_CASES = {
    "dropout": "dropout:start=0.05,steps=20", "nan_force": "nan_force:start=0.05",
    "nan_state": "nan_state:start=0.05", "spike": "spike:start=0.05,value=30",
    "drift": "drift:start=0.05,duration=0.1,rate=-20", "frozen": "frozen:start=0.05,duration=0.05",
    "delay": "delay:start=0.0,lag=3", "nan_model": "nan_model:start=0.05,steps=20",
    "garbage_model": "garbage_model:start=0.05,duration=0.05", "ood_speed": "ood_speed:speed=0.7",
    "surface_drop": "surface_drop:start=0.05,drop=0.002", "stiffness": "stiffness:scale=0.5",
    "bias": "bias:value=-3"}
#: The controller of the fault-kind cases (the supervisor's reactions are what they test).
FAULTED_CONTROLLER = "vaicam_safe"
#: Features beside the paper's form: (controller, config changes).
FEATURES = {
    "encoder": ("vaicam", {"plant": {"encoder_model": True}}),
    "pad_mu": ("vaicam", {"plant": {"surface": "pad_mu"}}),
    "mu_ramp": ("dfc", {"plant": {"surface": "mu_ramp"}}),
    "ft_filter": ("dfc", {"plant": {"ft_filter_cutoff_hz": 100.0}}),
    "critical_damping": ("dfc", {"impedance": {"damping_mode": "critical"}}),
    "dense": ("vaicam", {"optimizer": {"search": "dense"}}),
    "setpoint_beta": ("oracle", {"optimizer": {"beta_mode": "setpoint"}}),
    "supervisor_off": ("vaicam_plus", {"safety": {"supervisor": {"enabled": False}}}),
    # (the realised-error check off: it drops a seeded model's residual before any chatter)
    "chatter_fallback": ("vaicam_safe", {"safety": {"supervisor": {
        "chatter_response": "fallback", "error_factor": 0.0}}}),
    "horizon": ("perfect", {"optimizer": {"horizon_steps": 3}}),
    "lookahead": ("vaicam_plus", {"optimizer_plus": {"lookahead_steps": 3,
                                                     "spread_weight": 0.5}}),
    "exploration": ("dfc", {"episode": {"exploration_m": 0.002}}),
    "static": ("vaicam", {"episode": {"speed_mps": 0.0, "static_duration_s": 0.2}}),
    # issue 23: the suite's families, the adaptive DFC's optional parts
    "ramp": ("dfc_adaptive", {"plant": {"surface": "ramp_1"}}),
    "patch": ("vaicam_m_adaptive", {"plant": {"surface": "patch_0"}}),
    "wavy_surface": ("dfc_adaptive", {"plant": {"surface": "wavy_0"}}),
    "markov_lookahead": ("vaicam_m_plus", {"optimizer_plus": {"lookahead_steps": 3}}),
    "adaptive_guard": ("dfc_adaptive", {"plant": {"surface": "soft"},
                                        "dfc_adaptive": {"guard_n": 0.5, "rate_limit_mps": 0.02,
                                                         "feedforward": False}}),
    # the fci plant (issue 21): the command path, lost cycles, the F/T sensor's latency
    # and filter; its abort after too many lost cycles in a row; the wavy table
    "fci": ("vaicam", {"plant": {"hardware": "fci"}}),
    "fci_tuned": ("dfc_tuned", {"plant": {"hardware": "fci"}}),
    "fci_abort": ("dfc", {"plant": {"hardware": "fci", "fci_lost_cycle_rate": 0.6,
                                    "fci_lost_cycles_abort": 4}}),
    "wavy": ("dfc", {"plant": {"table_waviness_amp_m": 0.0005,
                               "table_waviness_wavelength_m": 0.02}}),
}
PLUGIN = "examples/my_controller.py:SpeedScheduledFF"

def cases(which: str = "all") -> dict[str, dict[str, Any]]:
    """The cases by name: ``{"controller", "faults", "config"}`` (``which``: ``"all"`` or
    ``"core"``: DFC, ORACLE and VAICAM nominal, the recorded cross-CPU digests)."""
    out: dict[str, dict[str, Any]] = {}
    for name in ("dfc", "oracle", "vaicam"):
        out[f"{name}/nominal"] = {"controller": name, "faults": None, "config": {}}
    if which == "core":
        return out
    for name in CONTROLLERS:
        out[f"{name}/nominal"] = {"controller": name, "faults": None, "config": {}}
        out[f"{name}/faulted"] = {"controller": name, "faults": list(FAULTED), "config": {}}
    for kind, spec in FAULT_CASES.items():     # the supervised VAICAM meets every fault
        out[f"{FAULTED_CONTROLLER}/fault:{kind}"] = {"controller": FAULTED_CONTROLLER,
                                                     "faults": [spec], "config": {}}
    for feature, (controller, changes) in FEATURES.items():
        out[f"{controller}/{feature}"] = {"controller": controller, "faults": None,
                                          "config": changes}
    out["plugin/nominal"] = {"controller": PLUGIN, "faults": None, "config": {}}
    return out


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run_case(case: dict[str, Any], models: dict[str, Any], loop: str = "auto") -> dict:
    """One case: ``{"columns": sha256, "metrics": {...}}``."""
    from vaicam.control.builders import make_residual_controller
    from vaicam.registry import controller_info
    from vaicam.rollout.episode import run_episode
    from vaicam.rollout.metrics import columns_digest, deterministic_metrics

    name = case["controller"]
    cfg = from_dict(_merge(_merge(BASE, {"episode": {"controller": name}}), case["config"]),
                    default_config())
    layout = controller_info(name).layout
    model = None
    if layout is not None:
        if layout not in models:
            models[layout] = seeded_model(LAYOUTS[layout], seed=len(layout))
        model = models[layout]
    opt, lay = make_residual_controller(cfg, None, model=model)
    res = run_episode(cfg, optimizer=opt, layout=lay, faults=case["faults"], loop=loop)
    return {"columns": columns_digest(res.columns),
            "metrics": json.loads(json.dumps(deterministic_metrics(res.metrics)))}


def behaviour_digests(which: str = "all", loop: str = "auto",
                      names: list[str] | None = None) -> dict[str, Any]:
    """``{"<controller>/<case>": {"columns": sha256, "metrics": {...}}}``."""
    models: dict[str, Any] = {}
    todo = cases(which)
    if names is not None:
        todo = {k: v for k, v in todo.items() if k in names}
    return {key: run_case(case, models, loop) for key, case in todo.items()}


def compare_digests(now: dict[str, Any], before: dict[str, Any]) -> list[str]:
    """The cases whose columns or metrics differ (and the ones present in only one)."""
    keys = sorted(set(now) | set(before))
    return [k for k in keys if json.dumps(now.get(k), sort_keys=True)
            != json.dumps(before.get(k), sort_keys=True)]


def run_digests(out: str | Path | None = None, compare: str | Path | None = None,
                which: str = "all", loop: str = "auto"
                ) -> tuple[dict[str, Any], list[str] | None]:
    """Compute the digests; write them to ``out``; compare with the file ``compare``
    (only the cases both have are compared when ``compare`` holds a subset)."""
    before = None
    if compare is not None:
        try:
            before = json.loads(Path(compare).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"cannot read the digests to compare with, {compare}: "
                              f"{exc}") from None
    now = behaviour_digests(which, loop)
    if out is not None:
        atomic_write_json(out, now)
    return now, (compare_digests(now, before) if before is not None else None)
