"""The control laws, written once: compiled by numba, or run by the Python interpreter.

Every law of the 1 kHz control period (the F/T read-out, the DFC, the supervisor's
checks, Algorithm 1's search, the ensemble forward, the impedance law, the safety
filter, the log row) is a plain function over float64 arrays and scalars, written in
the module of its concept and decorated with :func:`law`. The Python objects
(:class:`~vaicam.control.dfc.DirectForceController`, ...) keep their state in such
arrays and call these functions; the closed loop (:mod:`vaicam.rollout.episode`) calls
the same functions. There is no second implementation.

Execution (``VAICAM_CYCLE``, read once when this module is imported):

``auto``       (default) compiled by numba (``njit``, cached on disk) where numba
               imports; the interpreter otherwise, with one warning
``reference``  the interpreter: the very same functions, uncompiled (slow; the
               tests compare both executions bit for bit)
``compiled``   compiled; an error where numba is missing

Both executions give the same numbers: the laws use only IEEE operations whose result
does not depend on how they are executed (no BLAS, no reductions of numpy's, no
fast-math, explicit loop order; numba never contracts ``a * b + c`` into a fused
multiply-add without fast-math flags), so a result depends neither on the execution
nor on the CPU (``docs/design.md``, "Reproducible across machines").

State vectors. A law's state lives in a float64 vector whose slots come from a
generated table (:func:`slots`): ``DFC_S = slots("DFC_S", "integral_m z_ref_m
saturated")`` gives ``DFC_S.integral_m == 0`` and ``DFC_S.N == 3``, a named tuple that
numba folds into constants. A block of several slots is written ``name:size``; an
object embedded in another takes a block of the other's vector (``name:OTHER.N``).

Cache. Compiled laws are cached by numba (machine code, per CPU model) under
``NUMBA_CACHE_DIR`` when it is set, else next to the sources (``__pycache__``) when that
is writable, else in the user's cache folder (``~/.cache/vaicam/numba``). A cache
entry is valid only for the exact sources of every law module (:data:`LAW_MODULES`,
hashed together), so a change to one law recompiles every law that may call it.
"""

from __future__ import annotations

import collections
import hashlib
import os
import sys
from pathlib import Path
from typing import Any

from vaicam.errors import VaicamError
from vaicam.version import __version__

ENV = "VAICAM_CYCLE"
MODES = ("auto", "reference", "compiled")

#: The modules that define laws (their sources together stamp the compiled cache; a
#: test checks that every module with a law is listed).
LAW_MODULES = (
    "vaicam.jit",
    "vaicam.control.linalg",
    "vaicam.control.impedance",
    "vaicam.control.safety",
    "vaicam.control.dfc",
    "vaicam.control.adaptive",
    "vaicam.control.chatter",
    "vaicam.control.governor",
    "vaicam.control.supervisor",
    "vaicam.control.force_controller",
    "vaicam.control.cycle",
    "vaicam.control.optimizer",
    "vaicam.control.hybrid",
    "vaicam.ma.forward",
    "vaicam.plant.fci",
    "vaicam.plant.sensor",
    "vaicam.rollout.log",
    "vaicam.rollout.loop",
)


def _mode() -> str:
    mode = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise VaicamError(f"{ENV}={mode!r}: expected one of {', '.join(MODES)}")
    return mode


MODE = _mode()
try:  # numba is a core dependency; without it the laws run uncompiled
    if MODE == "reference":
        raise ImportError
    import numba as _numba
    from numba.core import caching as _caching

except ImportError:
    _numba = None
    _caching = None
    if MODE == "compiled":
        raise VaicamError(f"{ENV}=compiled, but numba does not import; install numba or "
                          f"unset {ENV}") from None
    if MODE == "auto":   # one line, once per process
        sys.stderr.write("vaicam: numba is not available: the control laws run uncompiled "
                         "(the same numbers, 20-100x slower); pip install numba\n")

#: Whether the laws run compiled in this process.
COMPILED = _numba is not None

_INLINE = os.environ.get("VAICAM_INLINE", "0") == "1"

#: Every law by qualified name (``module:function``), as decorated (the Python function).
LAWS: dict[str, Any] = {}


def slots(name: str, spec: str):
    """A generated slot table: ``spec`` lists slot names (``name`` or ``name:size``),
    in order; returns a named tuple of their offsets with ``N`` the total size (numba
    folds it into constants). Build ``spec`` with an f-string to embed another table's
    block (``f"... sup:{SUP_S.N}"``)."""
    names: list[str] = []
    offsets: list[int] = []
    off = 0
    for item in spec.split():
        n, _, size = item.partition(":")
        names.append(n)
        offsets.append(off)
        off += int(size) if size else 1
    names.append("N")
    offsets.append(off)
    return collections.namedtuple(name, names)(*offsets)


def sizes(table) -> dict[str, int]:
    """The size of every slot block of ``table`` (a test checks the tiling)."""
    items = list(table._asdict().items())
    return {n: items[i + 1][1] - o for i, (n, o) in enumerate(items[:-1])}


def law(fn=None, *, inline: bool = False):
    """Mark ``fn`` as a control law: compiled (``njit``, cached, no numba runtime: a law
    allocates nothing) where :data:`COMPILED`, else returned unchanged.

    ``inline``: numba inlines it into its callers (small helpers on the hot path).
    """
    def wrap(f):
        LAWS[f"{f.__module__}:{f.__qualname__}"] = f
        if not COMPILED:
            return f
        opts: dict[str, Any] = {"cache": True, "_nrt": False, "error_model": "numpy"}
        if inline and _INLINE:
            opts["inline"] = "always"
        return _numba.njit(**opts)(f)

    return wrap if fn is None else wrap(fn)


def py_function(f):
    """The Python function behind a law (itself when uncompiled)."""
    return getattr(f, "py_func", f)


# ------------------------------------------------------------------ cache
def _source_hash() -> str:
    h = hashlib.sha256(__version__.encode())
    for mod in LAW_MODULES:
        parts = mod.split(".")
        path = Path(__file__).parent.joinpath(*parts[1:]).with_suffix(".py")
        try:
            h.update(path.read_bytes())
        except OSError:
            h.update(mod.encode())
    return h.hexdigest()[:20]


def _user_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vaicam" / "numba"


def cache_dir() -> Path | None:
    """Where this process caches compiled laws (None: uncompiled, nothing cached)."""
    if not COMPILED:
        return None
    return Path(_LOCATOR_DIR[0]) if _LOCATOR_DIR else None


_LOCATOR_DIR: list[str] = []
_PKG_DIR = str(Path(__file__).parent)


if COMPILED:
    class _VaicamCacheLocator(_caching._CacheLocator):
        """numba cache locator for vaicam's laws: one folder per source hash."""

        _stamp: str | None = None

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            if _LOCATOR_DIR:
                self._cache_path = _LOCATOR_DIR[0]
            else:
                self._cache_path = self._choose()
            sub = os.path.relpath(os.path.dirname(py_file), _PKG_DIR).replace(os.sep, "_")
            self._cache_path_file = os.path.join(self._cache_path, sub)

        @staticmethod
        def _choose() -> str:
            stamp = _source_hash()
            user = os.environ.get("NUMBA_CACHE_DIR")
            candidates = ([os.path.join(user, "vaicam-" + stamp)] if user else []) + [
                os.path.join(_PKG_DIR, "__pycache__", "numba-" + stamp),
                str(_user_cache_dir() / stamp)]
            for path in candidates:
                try:
                    os.makedirs(path, exist_ok=True)
                    probe = os.path.join(path, f".probe-{os.getpid()}")
                    with open(probe, "w"):
                        pass
                    os.remove(probe)
                except OSError:
                    continue
                _LOCATOR_DIR.append(path)
                _prune(os.path.dirname(path), os.path.basename(path))
                return path
            raise OSError("no writable cache folder")

        def get_cache_path(self):
            return self._cache_path_file

        def get_source_stamp(self):
            if _VaicamCacheLocator._stamp is None:
                _VaicamCacheLocator._stamp = _source_hash()
            return _VaicamCacheLocator._stamp

        def get_disambiguator(self):
            return str(self._lineno)

        @classmethod
        def from_function(cls, py_func, py_file):
            if not os.path.abspath(py_file).startswith(_PKG_DIR + os.sep):
                return None
            try:
                self = cls(py_func, py_file)
                self.ensure_cache_path()
            except OSError:
                return None
            return self

    if _VaicamCacheLocator not in _caching.CacheImpl._locator_classes:
        _caching.CacheImpl._locator_classes.insert(0, _VaicamCacheLocator)


def _prune(parent: str, keep: str, max_age_s: float = 7 * 86400.0) -> None:
    """Remove the caches of earlier sources beside ``keep`` (folders of the same prefix
    not used for ``max_age_s``): every edit of a law makes a new folder."""
    import shutil
    import time

    prefix = keep.split("-")[0] + "-" if "-" in keep else ""
    try:
        entries = os.listdir(parent)
    except OSError:
        return
    now = time.time()
    for name in entries:
        if name == keep or not name.startswith(prefix):
            continue
        path = os.path.join(parent, name)
        try:
            if now - os.stat(path).st_mtime > max_age_s:
                shutil.rmtree(path, ignore_errors=True)
        except OSError:
            pass


def describe() -> str:
    """One line: how the laws run in this process."""
    if not COMPILED:
        why = f"{ENV}=reference" if MODE == "reference" else "numba not available"
        return f"uncompiled ({why})"
    where = cache_dir()
    return f"compiled (numba {_numba.__version__}; cache {where or 'not yet chosen'})"


__all__ = ["COMPILED", "ENV", "LAWS", "LAW_MODULES", "MODE", "MODES", "cache_dir",
           "describe", "law", "py_function", "sizes", "slots"]
