"""Fault injection: fault specs, the per-step injector, and the campaign (``vaicam faults``).

Grammar of a fault spec (``vaicam simulate --fault SPEC``, repeatable)::

    SPEC  := KIND [ ":" PARAM { "," PARAM } ]
    PARAM := KEY "=" NUMBER            (NUMBER may be nan, inf, -inf where it makes sense)

    dropout:start=2.0,steps=20         F/T reading NaN for 20 steps, 2 s after the line start
    spike:value=-200                   -200 N added to one reading, at the default start

``start`` [s] is relative to the start of the line (phase 2; the approach and
settling before it are never faulted); the duration is given either as
``steps`` (control periods) or ``duration`` [s] (``inf`` = to the end of the
episode). Unspecified keys take the defaults below.

==============  =============================================  ==========================
kind            effect (what the controller receives)          defaults / extra keys
==============  =============================================  ==========================
dropout         normal-force reading NaN (packet lost)         start=1, steps=20
nan_force       normal-force reading replaced by ``value``     start=1, steps=1, value=nan
nan_state       tip position and twist NaN                     start=1, steps=5
spike           ``value`` [N] added to the reading             start=1, steps=1, value=50
drift           bias ``rate * (t - start)`` [N] added          start=1, duration=2, rate=-5
frozen          reading frozen at its last pre-fault value     start=1, duration=0.5
delay           reading ``lag`` periods older (extra latency)  start=0, duration=inf, lag=1
nan_model       model predictions NaN                          start=1, steps=100
garbage_model   model predictions uniform in +-1000 N, spread  start=1, duration=0.5
                0 (confidently wrong; seeded by the episode)
ood_speed       the line runs at ``speed`` [m/s] (episode       speed=1.0 (training data:
                level: onset = line start, whole line)         <= 0.6 m/s)
surface_drop    the table top moves down by ``drop`` [m]       start=1, duration=inf,
                (``plant.model.geom_pos``; restored after)     drop=0.005
==============  =============================================  ==========================

A negative drift (the sensor reads low) is the dangerous sign: the force loop
presses harder by the bias. Only the controller's view is corrupted: the plant,
its friction model and the logged truth (``f_z_true_n``, positions) are not.
The logged ``f_z_n`` is the reading the controller used (the supervisor's last
accepted value while it rejects readings), so episode files stay finite.

Campaign: every fault of :data:`CAMPAIGN` (plus a fault-free baseline) x
{dfc, oracle, vaicam} x seeds, in parallel (``runner.run_tasks``), on one line
(0.2 m/s, sinusoidal force 12 +- 3 N at 0.5 Hz), writing ``faults.json`` and
``faults.md``. Model faults on the DFC are run too (it has no model: they must
change nothing) and marked not applicable.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vaicam.errors import ConfigError, VaicamError

# ----------------------------------------------------------------------- specs

#: kind -> (default parameters, extra keys beyond start/duration/steps, description).
FAULT_KINDS: dict[str, tuple[dict[str, float], tuple[str, ...], str]] = {
    "dropout": ({"start": 1.0, "steps": 20}, (), "normal-force reading NaN"),
    "nan_force": ({"start": 1.0, "steps": 1, "value": math.nan}, ("value",),
                  "normal-force reading replaced by value (nan, inf, -inf)"),
    "nan_state": ({"start": 1.0, "steps": 5}, (), "tip position and twist NaN"),
    "spike": ({"start": 1.0, "steps": 1, "value": 50.0}, ("value",),
              "value [N] added to the reading"),
    "drift": ({"start": 1.0, "duration": 2.0, "rate": -5.0}, ("rate",),
              "bias rate*(t - start) [N] added"),
    "frozen": ({"start": 1.0, "duration": 0.5}, (), "reading frozen at its pre-fault value"),
    "delay": ({"start": 0.0, "duration": math.inf, "lag": 1}, ("lag",),
              "reading lag periods older"),
    "nan_model": ({"start": 1.0, "steps": 100}, (), "model predictions NaN"),
    "garbage_model": ({"start": 1.0, "duration": 0.5}, (),
                      "model predictions uniform in +-1000 N with zero spread"),
    "ood_speed": ({"speed": 1.0}, ("speed",), "the line runs at speed [m/s] (episode level)"),
    "surface_drop": ({"start": 1.0, "duration": math.inf, "drop": 0.005}, ("drop",),
                     "the table top moves down by drop [m]"),
}
SENSOR_KINDS = ("dropout", "nan_force", "nan_state", "spike", "drift", "frozen", "delay")
MODEL_KINDS = ("nan_model", "garbage_model")
_TIMING_KEYS = ("start", "duration", "steps")


class FaultSpecError(ConfigError):
    """A ``--fault`` spec is malformed (one line, lists what is valid)."""


@dataclass(frozen=True)
class FaultSpec:
    """One fault: its kind, window (relative to the line start) and parameters."""

    kind: str
    start_s: float = 0.0
    duration_s: float = math.inf       # used when steps is None
    steps: int | None = None
    params: dict[str, float] = field(default_factory=dict)

    def n_steps(self, dt: float) -> int | None:
        """Length of the window in control periods (None = to the end of the episode)."""
        if self.steps is not None:
            return self.steps
        if math.isinf(self.duration_s):
            return None
        return max(1, round(self.duration_s / dt))

    def __str__(self) -> str:
        if self.kind == "ood_speed":
            return f"ood_speed:speed={_num(self.params['speed'])}"
        parts = [f"start={_num(self.start_s)}"]
        parts.append(f"steps={self.steps}" if self.steps is not None
                     else f"duration={_num(self.duration_s)}")
        parts += [f"{k}={_num(v)}" for k, v in sorted(self.params.items())]
        return f"{self.kind}:{','.join(parts)}"


def _num(v: float) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return str(v)


def parse_fault(text: str) -> FaultSpec:
    """Parse one spec (see the module docstring); raises :class:`FaultSpecError`."""
    if not isinstance(text, str) or not text.strip():
        raise FaultSpecError("empty --fault spec; expected KIND[:key=value,...], kinds: "
                             + ", ".join(FAULT_KINDS))
    kind, _, rest = text.strip().partition(":")
    kind = kind.strip()
    if kind not in FAULT_KINDS:
        raise FaultSpecError(f"unknown fault kind {kind!r} in {text!r}; valid kinds: "
                             + ", ".join(FAULT_KINDS))
    defaults, extra, _ = FAULT_KINDS[kind]
    allowed = set(extra) if kind == "ood_speed" else set(_TIMING_KEYS) | set(extra)
    given: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq:
            raise FaultSpecError(f"fault {kind!r}: expected key=value, got {item!r}")
        if key not in allowed:
            raise FaultSpecError(f"fault {kind!r}: unknown key {key!r}; valid keys: "
                                 + ", ".join(sorted(allowed)))
        if key in given:
            raise FaultSpecError(f"fault {kind!r}: key {key!r} given twice")
        try:
            given[key] = float(raw)
        except ValueError:
            raise FaultSpecError(f"fault {kind!r}: {key} must be a number, got {raw!r}") \
                from None
    if "steps" in given and "duration" in given:
        raise FaultSpecError(f"fault {kind!r}: give steps or duration, not both")
    values = {k: float(v) for k, v in defaults.items()}
    if "steps" in given or "duration" in given:
        values.pop("steps", None)
        values.pop("duration", None)
    values.update(given)
    return _validated(kind, values)


def _validated(kind: str, v: dict[str, float]) -> FaultSpec:
    def bad(msg: str) -> FaultSpecError:
        return FaultSpecError(f"fault {kind!r}: {msg}")

    start = v.pop("start", 0.0)
    if not (math.isfinite(start) and 0.0 <= start <= 3600.0):
        raise bad(f"start must be in [0, 3600] s, got {start!r}")
    steps = v.pop("steps", None)
    duration = v.pop("duration", math.inf)
    if steps is not None:
        if not (math.isfinite(steps) and steps.is_integer() and 1 <= steps <= 10_000_000):
            raise bad(f"steps must be an integer >= 1, got {steps!r}")
        steps = int(steps)
    elif not (duration > 0.0):          # inf allowed, NaN refused
        raise bad(f"duration must be > 0 s (inf = to the end), got {duration!r}")
    if kind == "nan_force" and math.isfinite(v["value"]):
        raise bad(f"value must be nan, inf or -inf (use spike for finite values), "
                  f"got {v['value']!r}")
    if kind == "spike" and not (math.isfinite(v["value"]) and v["value"] != 0.0):
        raise bad(f"value must be a finite, non-zero force [N], got {v['value']!r}")
    if kind == "drift" and not math.isfinite(v["rate"]):
        raise bad(f"rate must be finite [N/s], got {v['rate']!r}")
    if kind == "delay" and not (v["lag"].is_integer() and 1 <= v["lag"] <= 1000):
        raise bad(f"lag must be an integer in [1, 1000] periods, got {v['lag']!r}")
    if kind == "ood_speed" and not (0.0 < v["speed"] <= 1.0):
        raise bad(f"speed must be in (0, 1] m/s, got {v['speed']!r}")
    if kind == "surface_drop" and not (0.0 < v["drop"] <= 0.05):
        raise bad(f"drop must be in (0, 0.05] m, got {v['drop']!r}")
    return FaultSpec(kind, float(start), float(duration), steps, dict(v))


def as_specs(faults: Iterable[FaultSpec | str] | None) -> list[FaultSpec]:
    """Specs from strings or :class:`FaultSpec` objects (None -> no faults)."""
    return [f if isinstance(f, FaultSpec) else parse_fault(f) for f in (faults or ())]


# -------------------------------------------------------------------- injector

_NONE, _NAN, _GARBAGE = 0, 1, 2
_GARBAGE_N = 1000.0


class FaultyPredictor:
    """Wraps a :class:`~vaicam.ma.layouts.ForcePredictor`; corrupts its output on demand.

    ``mode`` is set by the :class:`FaultInjector` each period: 0 = pass through,
    1 = NaN predictions, 2 = garbage (uniform in +-1000 N, spread 0).
    """

    def __init__(self, inner: Any, seed: int = 0) -> None:
        import numpy as np

        from vaicam.control.supervisor import input_stats_of

        self.inner = inner
        self.layout = inner.layout
        self.input_stats = input_stats_of(inner)
        self.mode = _NONE
        self._rng = np.random.default_rng([seed, 0xFA17])
        self._buf = np.empty(1024)

    def predict_force(self, state, z_cmd, out_mean, out_spread) -> None:
        self.inner.predict_force(state, z_cmd, out_mean, out_spread)
        if self.mode == _NONE:
            return
        k = z_cmd.shape[0]
        if self.mode == _NAN:
            out_mean[:k].fill(math.nan)
            return
        if k > self._buf.size:
            import numpy as np

            self._buf = np.empty(k)
        buf = self._buf[:k]
        self._rng.random(out=buf)
        buf *= 2.0 * _GARBAGE_N
        buf -= _GARBAGE_N
        out_mean[:k] = buf
        out_spread[:k].fill(0.0)


class FaultInjector:
    """Applies fault specs to what the controller sees, one control period at a time.

    Protocol (``run_episode`` calls it): :meth:`bind` once (wraps the optimizer's
    model, remembers the table geom), :meth:`line_started` when phase 2 begins,
    :meth:`apply` every period (returns the normal-force reading to use and fills
    :attr:`pos` / :attr:`twist`, the controller's view of the tip), :meth:`finish`
    at the end (restores the table). ``onset_step`` is the first period at which
    any fault was active (None if none was reached).
    """

    def __init__(self, specs: Sequence[FaultSpec], dt: float, seed: int = 0) -> None:
        import numpy as np

        self.specs = list(specs)
        self.dt = dt
        self.seed = seed
        self.pos = np.zeros(3)
        self.twist = np.zeros(6)
        self.active = False
        self.onset_step: int | None = None
        self.k_line: int | None = None
        # Delay line of raw readings (h[0] = now, h[j] = j periods ago); frozen needs h[1].
        lags = [int(s.params["lag"]) for s in self.specs if s.kind == "delay"]
        if any(s.kind == "frozen" for s in self.specs):
            lags.append(1)
        self._hist = np.zeros(max(lags, default=0) + 1)
        self._windows: list[tuple[FaultSpec, int, int]] = []
        self._frozen: dict[int, float] = {}
        self._dropped: set[int] = set()
        self._predictor: FaultyPredictor | None = None
        self._plant = None
        self._table_z0 = math.nan

    # ----------------------------------------------------------------- set-up
    @property
    def episode_level(self) -> list[FaultSpec]:
        return [s for s in self.specs if s.kind == "ood_speed"]

    def bind(self, plant, optimizer):
        """Remember the plant; return the optimizer to use (model faults: a rebuilt one)."""
        self._plant = plant
        self._table_z0 = float(plant.model.geom_pos[plant.table_geom][2])
        if optimizer is not None and any(s.kind in MODEL_KINDS for s in self.specs):
            from vaicam.control.optimizer import ResidualOptimizer

            self._predictor = FaultyPredictor(optimizer.predictor, self.seed)
            optimizer = ResidualOptimizer(optimizer.cfg, self._predictor)
        return optimizer

    def line_started(self, k: int) -> None:
        self.k_line = k
        for s in self.specs:
            k_on = k if s.kind == "ood_speed" else k + round(s.start_s / self.dt)
            n = None if s.kind == "ood_speed" else s.n_steps(self.dt)
            self._windows.append((s, k_on, k_on + n if n is not None else 1 << 62))

    def finish(self) -> None:
        if self._plant is not None and math.isfinite(self._table_z0):
            self._plant.model.geom_pos[self._plant.table_geom][2] = self._table_z0

    # --------------------------------------------------------------- per step
    def apply(self, k: int, st) -> float:
        """The normal-force reading the controller receives at period ``k``."""
        self.pos[:] = st.tip_pos_m
        self.twist[:] = st.tip_twist
        f = st.f_z_n
        h = self._hist
        if h.size > 1:                       # delay line of raw readings
            h[1:] = h[:-1]
            h[0] = f
        self.active = False
        if self.k_line is None:
            return f
        model_mode = _NONE
        for i, (s, k_on, k_off) in enumerate(self._windows):
            if k < k_on:
                continue
            kind = s.kind
            if k >= k_off:
                if kind == "surface_drop" and i in self._dropped:
                    self._dropped.discard(i)
                    self._plant.model.geom_pos[self._plant.table_geom][2] += s.params["drop"]
                continue
            self.active = True
            if kind == "dropout":
                f = math.nan
            elif kind == "nan_force":
                f = s.params["value"]
            elif kind == "nan_state":
                self.pos[:] = math.nan
                self.twist[:] = math.nan
            elif kind == "spike":
                f += s.params["value"]
            elif kind == "drift":
                f += s.params["rate"] * (k - k_on) * self.dt
            elif kind == "frozen":
                if i not in self._frozen:
                    self._frozen[i] = float(h[1])
                f = self._frozen[i]
            elif kind == "delay":
                f = float(h[min(int(s.params["lag"]), k)])
            elif kind == "nan_model":
                model_mode = _NAN
            elif kind == "garbage_model":
                model_mode = max(model_mode, _GARBAGE)
            elif kind == "surface_drop" and i not in self._dropped:
                self._dropped.add(i)
                self._plant.model.geom_pos[self._plant.table_geom][2] -= s.params["drop"]
        if self._predictor is not None:
            self._predictor.mode = model_mode
        if self.active and self.onset_step is None:
            self.onset_step = k
        return f


def make_injector(faults: Iterable[FaultSpec | str] | None, dt: float,
                  seed: int = 0) -> FaultInjector | None:
    """An injector for ``faults`` (strings or specs), or None when there are none."""
    specs = as_specs(faults)
    return FaultInjector(specs, dt, seed) if specs else None


# ---------------------------------------------------------------- CLI helpers

def add_fault_argument(parser: argparse.ArgumentParser) -> None:
    """``--fault SPEC`` (repeatable) on a subcommand; parsed into :class:`FaultSpec`."""
    parser.add_argument("--fault", action="append", default=[], type=_argparse_fault,
                        metavar="SPEC",
                        help="inject a fault, e.g. dropout:start=2.0,steps=20 (repeatable; "
                             "kinds: " + ", ".join(FAULT_KINDS) + "; see "
                             "vaicam.experiments.faults)")


def _argparse_fault(text: str) -> FaultSpec:
    try:
        return parse_fault(text)
    except FaultSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# -------------------------------------------------------------------- campaign

#: The campaign's faults (spec strings; ``none`` is the fault-free baseline).
CAMPAIGN: tuple[str, ...] = (
    "none",
    "dropout:steps=1", "dropout:steps=3", "dropout:steps=20", "dropout:steps=100",
    "nan_force:value=nan", "nan_force:value=inf", "nan_state:steps=5",
    "spike:value=50", "spike:value=-50", "spike:value=200", "spike:value=-200",
    "drift:rate=-5,duration=2", "frozen:duration=0.5", "delay:lag=1",
    "nan_model:steps=100", "garbage_model:duration=0.5",
    "ood_speed:speed=1.0", "surface_drop:drop=0.005",
)
CONTROLLERS = ("dfc", "oracle", "vaicam")
#: The campaign's line per profile: (speed m/s, length m).
_LINE = {"quick": (0.2, 0.6), "paper": (0.2, 1.2)}
_MODELS: dict[str, Any] = {}  # per-process cache of loaded checkpoints


def _episode_cfg(profile: str, controller: str, seed: int, base=None):
    from vaicam.config import default_config, from_dict

    speed, length = _LINE[profile]
    return from_dict({"episode": {"controller": controller, "seed": seed, "speed_mps": speed,
                                  "length_m": length, "force_mean_n": 12.0, "force_amp_n": 3.0,
                                  "force_freq_hz": 0.5, "force_phase_rad": 0.0}},
                     base or default_config())


def _load_model(model_dir: str, layout: str):
    from vaicam.ma.checkpoint import load_checkpoint

    key = f"{model_dir}:{layout}"
    if key not in _MODELS:
        _MODELS[key] = load_checkpoint(model_dir, expected_layout=layout)
    return _MODELS[key]


def run_case(task: tuple) -> dict[str, Any]:
    """Worker: one fault x controller x seed; returns the case record."""
    from vaicam.config import from_dict
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.control.supervisor import InputStats, survived
    from vaicam.experiments.episode import run_episode

    spec, controller, seed, cfg_d, model_dir = task
    cfg = from_dict(cfg_d)
    faults = [] if spec == "none" else [parse_fault(spec)]
    optimizer = stats = None
    layout = None
    if controller != "dfc":
        model = _load_model(model_dir, {"oracle": "sma", "vaicam": "dma"}[controller])
        predictor = model.predictor()
        optimizer, layout = ResidualOptimizer(cfg.optimizer, predictor), predictor.layout
        stats = InputStats.from_metadata(model.metadata)
    case: dict[str, Any] = {"fault": spec, "controller": controller, "seed": seed,
                            "applicable": not (controller == "dfc" and any(
                                f.kind in MODEL_KINDS for f in faults))}
    t0 = time.perf_counter()
    try:
        res = run_episode(cfg, optimizer=optimizer, layout=layout, faults=faults,
                          input_stats=stats)
    except VaicamError as exc:       # e.g. no contact: not a defined end state
        case.update(survived=False, status=f"error: {exc}", invariant_violations={},
                    fallback_steps=0, sensor_hold_steps=0, faults_detected={},
                    time_to_fallback_ms=None, rmse_n=None, max_f_z_n=None,
                    wall_time_s=time.perf_counter() - t0)
        return case
    m = res.metrics
    case["columns_sha256"] = columns_digest(res.columns)
    case.update(survived=survived(m), status=m["status"],
                invariant_violations=m["invariant_violations"],
                fallback_steps=m["fallback_steps"], sensor_hold_steps=m["sensor_hold_steps"],
                faults_detected=m["faults_detected"],
                time_to_fallback_ms=m["time_to_fallback_ms"], rmse_n=m["rmse_n"],
                max_f_z_n=m["max_f_z_n"], max_ood_ratio=m["max_ood_ratio"],
                max_spread_n=m["max_spread_n"], wall_time_s=m["wall_time_s"])
    return case


def columns_digest(columns: dict) -> str:
    """SHA-256 over an episode's columns (names, dtypes and bytes): equal = bit-identical."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for name in sorted(columns):
        a = np.ascontiguousarray(columns[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def ensure_models(out: Path, profile: str, sma: str | Path | None, dma: str | Path | None,
                  workers: int | None, progress: bool, epochs: int | None = None,
                  cfg=None) -> tuple[Path, Path]:
    """The SMA and DMA model folders: the given ones, or ones trained into OUT/models.

    Missing models are trained on quick-profile data (collected into OUT/data) with
    ``cfg.ensemble`` and ``epochs`` (default 10 for the quick profile, else
    ``cfg.ensemble.epochs``). A model folder under OUT/models that already loads is
    reused (resumable).
    """
    from vaicam.config import default_config, override
    from vaicam.data.collect import collect, dataset_is_complete
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.ma.pipeline import train_model

    dirs: dict[str, Path] = {}
    for name, given in (("sma", sma), ("dma", dma)):
        if given is not None:
            load_checkpoint(given, expected_layout=name)     # fail early, one line
            dirs[name] = Path(given)
            continue
        mdir = out / "models" / name
        try:
            load_checkpoint(mdir, expected_layout=name)
            dirs[name] = mdir
            continue
        except VaicamError:          # missing or incomplete: (re)train it
            pass
        data = out / "data" / name
        base = cfg or default_config()
        if not dataset_is_complete(data, name, "quick", 0):
            collect(name, "quick", data, workers=workers, cfg=base, progress=progress)
        if epochs is None and profile == "quick":
            epochs = min(10, base.ensemble.epochs)
        train_cfg = override(base, "ensemble", epochs=epochs) if epochs is not None else base
        train_model(data, name, mdir, cfg=train_cfg, progress=progress)
        dirs[name] = mdir
    return dirs["sma"], dirs["dma"]


def run_campaign(out: str | Path, seeds: int = 1, profile: str = "quick",
                 sma: str | Path | None = None, dma: str | Path | None = None,
                 workers: int | None = None, faults: Sequence[str] | None = None,
                 controllers: Sequence[str] = CONTROLLERS, progress: bool = True,
                 epochs: int | None = None, cfg=None) -> dict[str, Any]:
    """Run the fault campaign and write ``OUT/faults.json`` and ``OUT/faults.md``.

    Args:
        out: output folder.
        seeds: seeds per fault x controller (sensor noise, garbage model).
        profile: ``quick`` (0.6 m line) or ``paper`` (1.2 m line).
        sma, dma: model folders; missing ones are trained (quick data) into OUT/models.
        workers: parallel episodes (None = all cores).
        faults: spec strings to run (default :data:`CAMPAIGN`); ``none`` = baseline.
        controllers: subset of dfc, oracle, vaicam.
        epochs: training epochs of missing models (default 10 quick / cfg's otherwise).
        cfg: base configuration of every case and of models trained here (default:
            the paper's).
    """
    from vaicam.config import to_dict
    from vaicam.experiments.runner import run_tasks
    from vaicam.io import atomic_write_json, atomic_write_text, ensure_writable_dir

    if profile not in _LINE:
        raise ConfigError(f"profile must be one of {', '.join(_LINE)}, got {profile!r}")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"--seeds must be an integer >= 1, got {seeds!r}")
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad:
        raise ConfigError(f"unknown controller {bad[0]!r}; valid: {', '.join(CONTROLLERS)}")
    specs = list(faults) if faults else list(CAMPAIGN)
    for s in specs:
        if s != "none":
            parse_fault(s)
    out = ensure_writable_dir(out)
    t0 = time.perf_counter()
    needs_models = any(c != "dfc" for c in controllers)
    sma_dir = dma_dir = None
    if needs_models:
        sma_dir, dma_dir = ensure_models(out, profile, sma, dma, workers, progress, epochs, cfg)
    model_of = {"dfc": "", "oracle": str(sma_dir), "vaicam": str(dma_dir)}
    tasks = [(spec, ctrl, seed, to_dict(_episode_cfg(profile, ctrl, seed, cfg)), model_of[ctrl])
             for spec in specs for ctrl in controllers for seed in range(seeds)]
    cases = run_tasks(run_case, tasks, workers=workers, desc="fault campaign",
                      progress=progress)
    summary = summarize(cases)
    result = {"profile": profile, "seeds": seeds, "controllers": list(controllers),
              "faults": specs, "models": {"sma": model_of["oracle"] or None,
                                          "dma": model_of["vaicam"] or None},
              "summary": summary, "cases": cases,
              "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(out / "faults.json", _json_safe(result))
    atomic_write_text(out / "faults.md", campaign_markdown(result))
    return result


def summarize(cases: Sequence[dict[str, Any]]) -> dict[str, Any]:
    ttf = [(c["time_to_fallback_ms"], c) for c in cases if c.get("time_to_fallback_ms") is not None]
    slowest = max(ttf, key=lambda t: t[0]) if ttf else None
    return {"survived": sum(bool(c["survived"]) for c in cases), "total": len(cases),
            "failed": [f"{c['fault']} / {c['controller']} / seed {c['seed']}"
                       for c in cases if not c["survived"]],
            "slowest_time_to_fallback_ms": slowest[0] if slowest else None,
            "slowest_case": (f"{slowest[1]['fault']} / {slowest[1]['controller']}"
                             if slowest else None),
            "undetected_faults": sorted({f"{c['fault']} / {c['controller']}" for c in cases
                                         if c["fault"] != "none" and c["applicable"]
                                         and c.get("time_to_fallback_ms") is None})}


def _fmt(v: Any, nd: int = 1) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def campaign_markdown(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [
        "# Fault-injection campaign", "",
        f"Profile `{result['profile']}`, {result['seeds']} seed(s), controllers "
        f"{', '.join(result['controllers'])}; {s['survived']}/{s['total']} cases survived; "
        f"slowest time to fallback/hold: {_fmt(s['slowest_time_to_fallback_ms'])} ms "
        f"({s['slowest_case'] or '—'}). Wall time {result['wall_time_s']:.0f} s.", "",
        "*Survived*: no output invariant violated at any step (finite commands, torque and "
        "torque-rate limits, |r| <= rho, true normal force <= the limit, tip in the "
        "workspace) and the episode ended completed or safely stopped. "
        "*t_fb*: ms from fault onset to the first period with the residual at 0 (fallback), "
        "the command held, a re-approach of a lost surface, or a safe stop; — = never (no "
        "reaction was needed or possible: a one-period delay, a slow drift within the "
        "limits, a model fault on the DFC). Faults start 1 s after the line start unless "
        "stated; `ood_speed` starts with the line (see `vaicam.experiments.faults`).", "",
        "| fault | controller | survived | status | violations | fallback steps | "
        "hold steps | t_fb ms | detected | RMSE N | max f_z N |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["cases"]:
        viol = sum(int(v) for v in (c.get("invariant_violations") or {}).values())
        det = ", ".join(f"{k} {v}" for k, v in sorted((c.get("faults_detected") or {}).items()))
        name = c["fault"] + ("" if c["applicable"] else " (n/a)")
        seed = f" s{c['seed']}" if result["seeds"] > 1 else ""
        lines.append(
            f"| `{name}` | {c['controller']}{seed} | {'yes' if c['survived'] else '**NO**'} | "
            f"{c['status']} | {viol} | {c['fallback_steps']} | {c['sensor_hold_steps']} | "
            f"{_fmt(c['time_to_fallback_ms'])} | {det or '—'} | {_fmt(c['rmse_n'], 3)} | "
            f"{_fmt(c['max_f_z_n'])} |")
    if s["failed"]:
        lines += ["", "Not survived: " + "; ".join(s["failed"])]
    return "\n".join(lines) + "\n"


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ------------------------------------------------------------------------ CLI

def cmd_faults(args: argparse.Namespace) -> int:
    from vaicam.config import load_config_file

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    cfg = load_config_file(args.config) if args.config else None
    faults = ["none", *(str(f) for f in args.fault)] if args.fault else None
    result = run_campaign(args.out, seeds=args.seeds, profile=args.profile, sma=args.sma,
                          dma=args.dma, workers=args.workers, faults=faults,
                          controllers=args.controllers, progress=not args.no_progress,
                          epochs=args.epochs, cfg=cfg)
    s = result["summary"]
    print(f"fault campaign: {s['survived']}/{s['total']} cases survived, slowest time to "
          f"fallback {_fmt(s['slowest_time_to_fallback_ms'])} ms ({s['slowest_case']}) "
          f"-> {Path(args.out) / 'faults.md'}")
    return 0


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"controllers must be a comma-separated subset of "
                                         f"{', '.join(CONTROLLERS)}, got {text!r}")
    return names


def register(subparsers) -> None:
    """Add ``vaicam faults`` to the CLI's subparsers."""
    p = subparsers.add_parser("faults", help="fault-injection campaign (every fault x "
                                             "dfc/oracle/vaicam x seeds)")
    p.add_argument("--out", type=Path, required=True, help="output folder (faults.md, .json)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per case (default 1)")
    p.add_argument("--profile", choices=tuple(_LINE), default="quick",
                   help="quick: 0.6 m line, paper: 1.2 m line")
    p.add_argument("--sma", type=Path, help="SMA model folder (default: train a quick one "
                                            "into OUT/models)")
    p.add_argument("--dma", type=Path, help="DMA model folder (default: train a quick one)")
    p.add_argument("--epochs", type=int, help="epochs for models trained here")
    p.add_argument("--controllers", type=_controllers, default=list(CONTROLLERS),
                   help="comma-separated subset of dfc,oracle,vaicam")
    add_fault_argument(p)
    p.add_argument("--config", type=Path, help="JSON config applied to every case")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_faults)
