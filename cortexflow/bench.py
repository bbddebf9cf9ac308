"""Deprecated path: see cortexflow.app.bench."""
from ._moved import moved

__getattr__ = moved(__name__, "cortexflow.app.bench")
