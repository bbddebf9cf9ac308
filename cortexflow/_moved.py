"""Old module paths that moved in the 0.2 layout: they keep working, with a DeprecationWarning."""
from __future__ import annotations

import importlib
import warnings

__all__ = ["moved"]


def moved(old: str, new: str):
    """A module ``__getattr__`` for ``old`` that forwards every name to module ``new``."""
    def __getattr__(name):
        if name.startswith("__"):
            raise AttributeError(name)
        warnings.warn(f"{old} moved to {new}; import {name} from there (or from cortexflow); "
                      f"{old} will be removed in 0.3", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(new), name)
    return __getattr__
