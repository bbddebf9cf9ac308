"""Sizes in bytes: parsing ``"8 GB"``, printing them, and the memory this machine has available."""
from __future__ import annotations

import os
import re

__all__ = ["parse_bytes", "format_bytes", "available_memory"]

_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9, "t": 1e12, "tb": 1e12,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def parse_bytes(text) -> int:
    """Bytes from ``"8 GB"``, ``"512M"``, ``"2GiB"`` or a number of bytes.

    >>> parse_bytes("1.5 GB"), parse_bytes("512 MiB"), parse_bytes(1000)
    (1500000000, 536870912, 1000)
    """
    match = re.fullmatch(r"\s*([0-9.]+(?:e[0-9]+)?)\s*([a-z]*)\s*", str(text).lower())
    if match is None or match.group(2) not in _UNITS:
        raise ValueError(f"expected a size such as '8 GB', '512 MB' or '2 GiB', got {text!r}")
    try:
        value = float(match.group(1)) * _UNITS[match.group(2)]
    except ValueError:
        raise ValueError(f"expected a size such as '8 GB', '512 MB' or '2 GiB', got {text!r}") from None
    if not value > 0:
        raise ValueError(f"expected a size > 0, got {text!r}")
    return int(value)


def format_bytes(n) -> str:
    """``n`` bytes in words (``3.2 GB``)."""
    n = float(n)
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1000


def available_memory() -> int:
    """Bytes of memory a new allocation can have now without swapping (Linux: ``MemAvailable``;
    elsewhere the physical memory)."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
