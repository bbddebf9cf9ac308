"""The package logger and its switch (MNE-Python's convention, in small).

Messages about progress and choices made (the spacing picked, the rank kept, a cache
hit) go to the ``cortexflow`` logger at INFO; ``warnings.warn`` is kept for what the
caller must act on (a constraint the input violates, sensors far from the scalp).
Long-running functions take ``verbose=None`` (None: the package level; True: INFO;
False: WARNING; or a level name) and show progress bars at INFO and below.
"""
from __future__ import annotations

import contextlib
import logging
import sys

__all__ = ["logger", "set_log_level", "use_log_level", "progress_bar", "warnings_to_log"]

logger = logging.getLogger("cortexflow")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("cortexflow: %(message)s"))
    logger.addHandler(_handler)
    logger.propagate = False
    logger.setLevel(logging.WARNING)


def _as_level(verbose):
    if verbose is None:
        return None
    if isinstance(verbose, bool):
        return logging.INFO if verbose else logging.WARNING
    if isinstance(verbose, str) and verbose.upper() in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
        return getattr(logging, verbose.upper())
    if isinstance(verbose, int):
        return verbose
    raise ValueError(f"verbose must be None, a bool, a level name (DEBUG, INFO, WARNING, ERROR) or an int, "
                     f"got {verbose!r}")


def set_log_level(verbose="WARNING"):
    """Set the level of the ``cortexflow`` logger; returns the previous level.

    ``verbose``: True (INFO: messages and progress bars), False (WARNING), a level name
    or number.
    """
    previous = logger.level
    level = _as_level(verbose)
    logger.setLevel(logging.WARNING if level is None else level)
    return previous


@contextlib.contextmanager
def use_log_level(verbose):
    """Within the block, log at ``verbose``'s level (None: leave it as it is)."""
    level = _as_level(verbose)
    if level is None:
        yield
        return
    previous = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(previous)


def progress_bar(total, desc: str, unit: str = "it", initial: int = 0, show: bool | None = None):
    """A tqdm bar; by default shown when the logger is at INFO or below and stderr is a terminal.

    ``show`` True or False overrides that (a caller's explicit ``progress=`` argument).
    """
    from tqdm.auto import tqdm

    if show is None:
        show = logger.getEffectiveLevel() <= logging.INFO and sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not show, leave=False)


@contextlib.contextmanager
def warnings_to_log():
    """Within the block, Python warnings become one-line ``cortexflow`` log records at WARNING.

    The command line runs in it, so that ``--quiet`` (level ERROR) silences them and
    otherwise they read ``cortexflow: warning: ...`` rather than a source line.
    """
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        logger.warning("warning: %s", message)

    previous = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous
