"""The controllers vaicam knows, as one table.

Every place that lists controllers reads this table: the choices of
``episode.controller`` (:mod:`vaicam.config`), the ``--controller`` help of the
command line, the layout check when a model is loaded, the experiments and the
smoke test that runs every controller. How a row is *built* (optimizer, model,
loop hooks) is :mod:`vaicam.control.builders`, dispatched on :attr:`ControllerInfo.kind`;
adding a controller of an existing kind (say, the residual optimizer on a new
state layout) is one row here.

Supervision. The paper's ORACLE and VAICAM have no supervisor: their rows run
without it (``supervised=False``, applied by the simulated episode as
``safety.supervisor.enabled``); ``oracle_safe`` and ``vaicam_safe`` are the same
controllers with it (``supervised=True``). Every other row, and every plug-in,
follows the configuration (on by default). The robot-side controller
(:class:`~vaicam.control.robot.VaicamRobotController`) and the Gymnasium environment
take the configuration as given: the supervisor stays on there.

Kinds:

``dfc``            impedance + PI force loop on the z setpoint, no residual (the row's
                   ``dfc_gains`` names the config section its PI gains come from:
                   ``dfc`` = the paper's, ``dfc_tuned`` = ``vaicam tune-dfc``'s; with
                   ``adaptive`` the PI is scheduled on a stiffness estimate,
                   :mod:`vaicam.control.adaptive`, its nominal gains those of ``dfc_gains``)
``residual``       DFC + the residual optimizer of Algorithm 1 on a learned model
``residual_plus``  the same with the VAICAM+ additions (``cfg.optimizer_plus``)
``perfect``        DFC + the same optimizer on the simulator itself (no model)
``hybrid``         hybrid force-impedance control (its own torque law, no residual)
``plugin``         DFC + a researcher's own residual policy (:mod:`vaicam.control.plugin`),
                   found by import path or entry point (below)

Plug-in controllers (docs/own_controller.md). A name that is not a row of the
table is resolved, the first time it is asked for, as

* an import path ``package.module:Class`` (the module must be importable: installed,
  or on ``PYTHONPATH``), or a file path ``path/to/file.py:Class``;
* or the name of an entry point of group :data:`ENTRY_POINT_GROUP`
  (``[project.entry-points."vaicam.controllers"]`` in the plug-in's pyproject.toml).

The class gets a row of kind ``plugin`` named by that string (so tables, labels,
plots and caches key on it), its ``label`` (default: the name), the model layout
it declares in ``layout`` (default None: model-free) and a fingerprint of its
source file (an edited plug-in never reuses cached episodes). Since the name is
a string, worker processes resolve it again on their own (``spawn``). A name that
cannot be resolved is a :class:`~vaicam.errors.ConfigError` saying what failed.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
import inspect
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vaicam.errors import ConfigError

KINDS = ("dfc", "residual", "residual_plus", "perfect", "hybrid", "plugin")
#: The entry-point group plug-in controllers register under (importlib.metadata).
ENTRY_POINT_GROUP = "vaicam.controllers"
#: State layouts a plug-in may declare (it then gets that model; see control.plugin).
PLUGIN_LAYOUTS = ("sma", "dma", "dmap")
#: The Markov model of VAICAM-M (issue 13): the best of the new layouts on the
#: validation plans (docs/extensions.md), trained on the ``mixed`` data variant.
VAICAM_M_LAYOUT = "dma_hist"
#: Config sections that hold a set of DFC PI gains (``kp_mpn``, ``ki_mpns``).
DFC_GAIN_SECTIONS = ("dfc", "dfc_tuned")


@dataclass(frozen=True)
class ControllerInfo:
    """One controller: its name, what it is, the model layout it needs (if any) and
    whether it runs with the safety supervisor (``supervised``)."""

    name: str
    summary: str
    kind: str = "dfc"
    layout: str | None = None  # state layout of the model it needs; None = model-free
    dfc_gains: str = "dfc"     # config section of the DFC's PI gains (kp_mpn, ki_mpns)
    label: str = ""            # name in tables and plots ("" = the report's own label)
    #: the DFC is the adaptive one (vaicam.control.adaptive, cfg.dfc_adaptive)
    adaptive: bool = False
    #: whether its episodes run with the safety supervisor (``safety.supervisor.enabled``):
    #: False = the paper's form (ORACLE and VAICAM have none in the paper), True = on,
    #: None = as the configuration says (the default: on)
    supervised: bool | None = None
    #: kind ``plugin``: the policy class, and the sha256 of its source file
    factory: Any = field(default=None, compare=False, repr=False)
    fingerprint: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"controller {self.name!r}: unknown kind {self.kind!r}")
        if self.kind == "plugin":
            if self.layout is not None and self.layout not in PLUGIN_LAYOUTS:
                raise ValueError(f"controller {self.name!r}: layout must be one of "
                                 f"{', '.join(PLUGIN_LAYOUTS)} or None, got {self.layout!r}")
        elif (self.layout is None) == (self.kind in ("residual", "residual_plus")):
            raise ValueError(f"controller {self.name!r}: learned kinds need a layout, "
                             "the others none")
        if self.dfc_gains not in DFC_GAIN_SECTIONS:
            raise ValueError(f"controller {self.name!r}: unknown dfc_gains "
                             f"{self.dfc_gains!r}")

    @property
    def needs_model(self) -> bool:
        return self.layout is not None

    @property
    def is_plugin(self) -> bool:
        return self.kind == "plugin"


class ControllerChoices(tuple):
    """The built-in names (iteration, ``--help``) that also *contain* every name that
    looks like a plug-in (``module:Class`` or an entry point); :func:`controller_info`
    then resolves it, or says why it cannot."""

    def __contains__(self, name: object) -> bool:
        return tuple.__contains__(self, name) or (
            isinstance(name, str) and (name in PLUGINS or ":" in name
                                       or name in entry_point_names()))


CONTROLLERS: dict[str, ControllerInfo] = {c.name: c for c in (
    ControllerInfo("dfc", "impedance + PI direct force control (the paper's baseline, "
                   "the paper's gains)"),
    ControllerInfo("dfc_tuned", "the same DFC with PI gains from 'vaicam tune-dfc' on the "
                   "DMA training plans (cfg.dfc_tuned)", dfc_gains="dfc_tuned"),
    ControllerInfo("oracle", "DFC + residual optimizer on an SMA model (static data), as in "
                   "the paper: no supervisor", "residual", "sma", supervised=False),
    ControllerInfo("vaicam", "DFC + residual optimizer on a DMA model (moving data), as in "
                   "the paper: no supervisor", "residual", "dma", supervised=False),
    ControllerInfo("oracle_safe", "ORACLE with the safety supervisor (model trust, the "
                   "continuous hand-over to its DFC)", "residual", "sma", supervised=True),
    ControllerInfo("vaicam_safe", "VAICAM with the safety supervisor (model trust, the "
                   "continuous hand-over to its DFC)", "residual", "dma", supervised=True),
    ControllerInfo("vaicam_plus", "VAICAM + the additions of cfg.optimizer_plus "
                   "(residual bleed)", "residual_plus", "dma"),
    ControllerInfo("vaicam_p", "VAICAM on a DMA-P model (tangential position in the state)",
                   "residual", "dmap"),
    ControllerInfo("vaicam_m", "VAICAM-M: VAICAM on the Markov model (command increment and "
                   "a one-step history as inputs; mixed excitation data)", "residual",
                   VAICAM_M_LAYOUT),
    ControllerInfo("vaicam_m_plus", "VAICAM-M with the residual bleed of VAICAM+ "
                   "(cfg.optimizer_plus)", "residual_plus", VAICAM_M_LAYOUT),
    ControllerInfo("vaicam_m_tuned", "VAICAM-M on the tuned DFC (cfg.dfc_tuned) as its base",
                   "residual", VAICAM_M_LAYOUT, dfc_gains="dfc_tuned"),
    ControllerInfo("vaicam_m_plus_tuned", "VAICAM-M with the bleed, on the tuned DFC",
                   "residual_plus", VAICAM_M_LAYOUT, dfc_gains="dfc_tuned"),
    ControllerInfo("dfc_adaptive", "the DFC scheduled on an online contact-stiffness "
                   "estimate, with the setpoint feedforward (cfg.dfc_adaptive; nominal gains "
                   "cfg.dfc_tuned)", dfc_gains="dfc_tuned", adaptive=True),
    ControllerInfo("vaicam_m_adaptive", "VAICAM-M on the adaptive DFC as its base",
                   "residual", VAICAM_M_LAYOUT, dfc_gains="dfc_tuned", adaptive=True),
    ControllerInfo("perfect", "DFC + residual optimizer on the simulator itself "
                   "(one-step perfect-model reference, noise-free; no --model)", "perfect"),
    ControllerInfo("hybrid", "idealised hybrid force-impedance controller (the simulator's "
                   "exact task-space model; no residual)", "hybrid"),
)}

#: The plug-in controllers resolved in this process (rows of kind ``plugin``; kept apart
#: from the built-in table, which the smoke tests and digests iterate).
PLUGINS: dict[str, ControllerInfo] = {}

#: Controller names in table order (the choices of ``episode.controller``).
NAMES: tuple[str, ...] = ControllerChoices(CONTROLLERS)
#: Controllers that need no model folder.
MODEL_FREE: tuple[str, ...] = tuple(n for n, c in CONTROLLERS.items() if not c.needs_model)


def controller_info(name: str) -> ControllerInfo:
    """The row of ``name`` (a plug-in is resolved and added the first time); a
    :class:`~vaicam.errors.ConfigError` listing the valid names otherwise."""
    row = CONTROLLERS.get(name) or PLUGINS.get(name)
    if row is not None:
        return row
    if isinstance(name, str) and (":" in name or name in entry_point_names()):
        return register_plugin(name)
    raise ConfigError(unknown_controller(name, NAMES, "valid controllers"))


def unknown_controller(name: object, valid, what: str = "valid") -> str:
    """The one-line error for an unknown controller name: a close built-in name ("did you
    mean"), the valid ones, and that a plug-in path or entry point is accepted."""
    import difflib

    close = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return (f"unknown controller {name!r}{hint}; {what}: {', '.join(valid)}, or your own: an "
            "import path 'package.module:Class', a file 'path/file.py:Class' or an entry "
            f"point of group {ENTRY_POINT_GROUP} (docs/own_controller.md)")


def controller_name(text: str) -> str:
    """``text`` if it names a controller (a built-in, or what looks like a plug-in: it is
    resolved when the config is checked); ConfigError with a suggestion otherwise (the
    ``--controller`` flag's type)."""
    if text in NAMES:
        return text
    raise ConfigError(unknown_controller(text, NAMES, "valid controllers"))


# ----------------------------------------------------------------- plug-ins
def entry_point_names() -> dict[str, str]:
    """``{name: "module:attr"}`` of the installed entry points of :data:`ENTRY_POINT_GROUP`."""
    return {ep.name: ep.value
            for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def register_plugin(name: str) -> ControllerInfo:
    """Resolve the plug-in ``name`` (import path, file path or entry point), check it and
    add its row to :data:`PLUGINS`; returns the row."""
    target = name if ":" in name else entry_point_names().get(name)
    if target is None:
        raise ConfigError(f"unknown controller {name!r}: no entry point of that name in "
                          f"group {ENTRY_POINT_GROUP}")
    cls = _load(name, target)
    for attr in ("reset", "step"):
        if not callable(getattr(cls, attr, None)):
            raise ConfigError(f"plug-in controller {name!r}: {target} has no method "
                              f"{attr}() (the protocol: vaicam.control.plugin.ResidualPolicy)")
    if not callable(cls):
        raise ConfigError(f"plug-in controller {name!r}: {target} is not a class or factory")
    layout = getattr(cls, "layout", None)
    if layout is not None and layout not in PLUGIN_LAYOUTS:
        raise ConfigError(f"plug-in controller {name!r}: layout must be one of "
                          f"{', '.join(PLUGIN_LAYOUTS)} or None, got {layout!r}")
    _check_constructor(name, target, cls, layout)
    label = getattr(cls, "label", None)
    doc = (inspect.getdoc(cls) or "").strip().splitlines()
    row = ControllerInfo(name, doc[0] if doc else f"plug-in {target}", "plugin", layout,
                         label=label if isinstance(label, str) and label else name,
                         factory=cls, fingerprint=_source_sha(cls))
    PLUGINS[name] = row
    return row


def _check_constructor(name: str, target: str, cls: Any, layout: str | None) -> None:
    """ConfigError (one line) if ``cls(cfg)`` (``cls(cfg, model=...)`` with a layout)
    cannot be called, found from its signature before anything runs."""
    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):      # not introspectable (a C type): try at run time
        return
    call = "cls(cfg, model=...)" if layout is not None else "cls(cfg)"
    try:
        sig.bind(None, model=None) if layout is not None else sig.bind(None)
    except TypeError as exc:
        raise ConfigError(f"plug-in controller {name!r}: {target}{sig} cannot be called as "
                          f"{call} ({exc}); the protocol: __init__(self, cfg"
                          + (", model=None" if layout is not None else "")
                          + ") (vaicam.control.plugin.ResidualPolicy)") from None


def _load(name: str, target: str) -> Any:
    """The object ``target`` (``module:attr`` or ``file.py:attr``) names; ConfigError
    (one line: what failed) otherwise."""
    mod_name, _, attr = target.rpartition(":")
    if not mod_name or not attr:
        raise ConfigError(f"plug-in controller {name!r}: expected 'package.module:Class' or "
                          f"'path/file.py:Class', got {target!r}")
    try:
        module = _import_file(mod_name) if mod_name.endswith(".py") else \
            importlib.import_module(mod_name)
    except ConfigError as exc:
        raise ConfigError(f"plug-in controller {name!r}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - any import failure is one line
        first = (str(exc).strip().splitlines() or ["no message"])[0]
        raise ConfigError(f"plug-in controller {name!r}: cannot import {mod_name!r} "
                          f"({type(exc).__name__}: {first})") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"plug-in controller {name!r}: module {mod_name!r} has no "
                              f"attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def _import_file(path_text: str):
    """Import a plug-in from a ``.py`` file (relative paths: from the working directory)."""
    path = Path(path_text).resolve()
    if not path.is_file():
        raise ConfigError(f"file {path_text!r} not found (relative to {Path.cwd()})")
    mod = "vaicam_plugin_" + re.sub(r"\W", "_", path.stem) + "_" + \
        hashlib.sha256(str(path).encode()).hexdigest()[:8]
    if mod in sys.modules:
        return sys.modules[mod]
    spec = importlib.util.spec_from_file_location(mod, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod] = module          # dataclasses and pickling look modules up here
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[mod]
        raise
    return module


def _source_sha(obj: Any) -> str:
    """sha256 of the file that defines ``obj`` ("" when it has none)."""
    try:
        src = inspect.getsourcefile(obj)
    except TypeError:
        return ""
    if not src or not Path(src).is_file():
        return ""
    return hashlib.sha256(Path(src).read_bytes()).hexdigest()


def is_plugin_name(name: str) -> bool:
    """Whether ``name`` (a valid controller name) is a plug-in, not a built-in row."""
    return name not in CONTROLLERS


def file_stem(name: str) -> str:
    """``name`` as one folder name (plug-in names hold ':' '/' '.'; built-ins are unchanged)."""
    return name if tuple.__contains__(NAMES, name) else re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def label_of(name: str) -> str | None:
    """A plug-in's label (None for the built-ins: the report labels those)."""
    row = PLUGINS.get(name)
    return row.label if row is not None else None


def layout_of(name: str) -> str | None:
    """The state layout the controller's model must have (None: it needs no model)."""
    return controller_info(name).layout


def help_text() -> str:
    """One line per controller, for ``--help``."""
    return "; ".join(f"{c.name}: {c.summary}" + (f" [--model: {c.layout}]" if c.layout else "")
                     for c in CONTROLLERS.values() if not c.is_plugin) + (
        "; or your own: 'package.module:Class', 'file.py:Class' or an entry point of "
        f"group {ENTRY_POINT_GROUP} (docs/own_controller.md)")
