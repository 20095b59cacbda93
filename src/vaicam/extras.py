"""Optional dependencies: import them, or say in one line which extra installs them."""

from __future__ import annotations

import importlib
from types import ModuleType

from vaicam.errors import MissingExtraError


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import an optional dependency or raise a one-line :class:`MissingExtraError`.

    Args:
        module: the module to import (``"onnxruntime"``).
        extra: the vaicam extra that installs it (``"onnx"``).
        what: the feature that needs it, for the message (``"ONNX export"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(
            f"{what} needs the '{extra}' extra ({module} is not installed): "
            f"pip install 'vaicam[{extra}]'") from None
