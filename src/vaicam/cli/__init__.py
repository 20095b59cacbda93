"""The ``vaicam`` command line: every sub-command, and nothing else parses argv.

==================  ====================================================
module              sub-commands
==================  ====================================================
``cli.run``         ``simulate``, ``collect``, ``train``
``cli.study``       ``experiment``, ``reproduce``, ``headline``, ``bench``, ``faults``,
                    ``tune-hybrid``, ``tune-dfc``, ``tune-adaptive``, ``tune-plus``, ``dfc-gain``
``cli.ecosystem``   ``export``, ``render``, ``export-trace``
==================  ====================================================

Every user mistake (bad flag value, unknown config key, corrupted model or
dataset, unwritable output) is reported as one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from vaicam.cli import ecosystem, run, study
from vaicam.cli.common import Parser
from vaicam.errors import VaicamError
from vaicam.version import __version__

#: The modules that add sub-commands, in the order of ``vaicam --help``.
COMMAND_MODULES = (run, study, ecosystem)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="vaicam", description=(
        "Learned force control on a simulated Franka Panda: DFC, ORACLE and VAICAM "
        "(ICINCO 2025), reproducible end to end."))
    p.add_argument("--version", action="version", version=f"vaicam {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for module in COMMAND_MODULES:
        module.register(sub)
    return p


def _single_threaded_blas():
    """One BLAS thread per process: vaicam parallelises over processes, and the tiny
    matrices of the control loop get slower (up to 8x under load) with more threads."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a core dependency
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _check_mujoco_gl() -> None:
    """With ``MUJOCO_GL`` set, MuJoCo loads that OpenGL backend at import: a missing
    library (OSMesa, EGL) is then a traceback from deep inside PyOpenGL. Import it here
    (before any command) and turn such a failure into one line."""
    backend = os.environ.get("MUJOCO_GL")
    if not backend or "mujoco" in sys.modules:
        return
    try:
        import mujoco  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any backend failure is one line
        text = str(exc).strip().splitlines()
        raise VaicamError(f"MuJoCo cannot start with MUJOCO_GL={backend} "
                          f"({type(exc).__name__}: {text[0] if text else 'no message'}); "
                          "install the backend's library (egl: libegl1, osmesa: libosmesa6) "
                          "or unset MUJOCO_GL") from None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        _check_mujoco_gl()
        with _single_threaded_blas():
            return int(args.func(args) or 0)
    except VaicamError as exc:
        print(f"vaicam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vaicam: interrupted", file=sys.stderr)
        return 130
