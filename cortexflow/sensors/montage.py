"""Electrode montages: names and 3-D positions in metres.

A :class:`Montage` holds channel names and positions in **metres** (SI, as in
MNE-Python) in whatever frame the source used.  Readers convert from the unit the
source declares; nothing is guessed silently.
"""
from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field

import numpy as np

from ..utils.units import length_factor

__all__ = ["Montage", "read_montage", "length_factor"]

def _duplicates(names):
    seen, dup = set(), []
    for name in names:
        key = name.lower()
        if key in seen and key not in (d.lower() for d in dup):
            dup.append(name)
        seen.add(key)
    return dup


@dataclass(frozen=True)
class Montage:
    """Channel names and positions.

    Parameters
    ----------
    names : sequence of str
        Channel names, unique ignoring case.
    positions : array_like, shape (n_channels, 3)
        Positions in metres.
    source : str
        Where the montage came from (file name or built-in name), used in messages.
    """

    names: tuple
    positions: np.ndarray
    source: str = field(default="")

    def __post_init__(self):
        names = tuple(str(n).strip() for n in self.names)
        pos = np.array(self.positions, dtype=np.float64)
        where = f"montage {self.source!r}" if self.source else "montage"
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"{where}: positions must have shape (n_channels, 3), got {pos.shape}")
        if len(names) != len(pos):
            raise ValueError(f"{where}: {len(names)} names but {len(pos)} positions")
        if len(names) == 0:
            raise ValueError(f"{where}: no channels")
        dup = _duplicates(names)
        if dup:
            raise ValueError(f"{where}: duplicate channel names (ignoring case): {dup}")
        bad = [n for n, p in zip(names, pos) if not np.all(np.isfinite(p))]
        if bad:
            raise ValueError(f"{where}: channels without finite positions: {bad}")
        pos.setflags(write=False)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "positions", pos)

    def __len__(self):
        return len(self.names)

    def index(self, names, what="channels"):
        """Indices of ``names`` in the montage, matched ignoring case.

        Raises a ValueError listing every name not found and every duplicate.
        """
        names = [str(n).strip() for n in names]
        dup = _duplicates(names)
        if dup:
            raise ValueError(f"{what}: duplicate channel names (ignoring case): {dup}")
        lookup = {n.lower(): i for i, n in enumerate(self.names)}
        missing = [n for n in names if n.lower() not in lookup]
        if missing:
            raise ValueError(
                f"{what}: {len(missing)} channel(s) have no position in montage "
                f"{self.source!r}: {missing}"
            )
        return np.array([lookup[n.lower()] for n in names], dtype=np.intp)

    def pick(self, names, *, extra="ignore"):
        """Montage restricted to and ordered as ``names`` (matched ignoring case).

        Parameters
        ----------
        names : sequence of str
            Channels wanted, in the order wanted.  The names are kept as given.
        extra : {'ignore', 'raise'}
            What to do with montage channels not in ``names``.

        Returns
        -------
        montage : Montage
        """
        idx = self.index(names)
        if extra == "raise":
            wanted = {n.lower() for n in names}
            left = [n for n in self.names if n.lower() not in wanted]
            if left:
                raise ValueError(f"montage {self.source!r}: extra channels not in the data: {left}")
        elif extra != "ignore":
            raise ValueError(f"extra: expected 'ignore' or 'raise', got {extra!r}")
        return Montage(tuple(str(n).strip() for n in names), self.positions[idx], self.source)

    def exclude(self, bads):
        """Montage without the channels ``bads`` (matched ignoring case; all must exist)."""
        self.index(bads, what="bad channels")
        drop = {b.strip().lower() for b in bads}
        keep = [n for n in self.names if n.lower() not in drop]
        return self.pick(keep)

    def with_positions(self, positions):
        """Same channels at new positions (metres)."""
        return Montage(self.names, positions, self.source)


def _read_table(path, unit_factor):
    """Rows (name, x, y, z) of a CSV/TSV file, header optional."""
    delimiter = "," if path.lower().endswith(".csv") else "\t"
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = [r for r in csv.reader(fh, delimiter=delimiter) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty montage file")
    head = [c.strip().lower() for c in rows[0]]
    if "name" in head:
        missing = [c for c in ("name", "x", "y", "z") if c not in head]
        if missing:
            raise ValueError(f"{path}: header lacks column(s) {missing}; expected name, x, y, z")
        cols = [head.index(c) for c in ("name", "x", "y", "z")]
        rows = rows[1:]
    else:
        cols = [0, 1, 2, 3]
    names, pos, unknown = [], [], []
    for lineno, row in enumerate(rows, start=2 if "name" in head else 1):
        if len(row) <= max(cols):
            raise ValueError(f"{path}: line {lineno} has {len(row)} fields, expected name, x, y, z")
        name = row[cols[0]].strip()
        values = [row[c].strip() for c in cols[1:]]
        if any(v.lower() == "n/a" for v in values):
            unknown.append(name)
            continue
        try:
            xyz = [float(v) for v in values]
        except ValueError:
            raise ValueError(f"{path}: line {lineno} ({name!r}): x, y, z must be numbers, got {values}") from None
        names.append(name)
        pos.append(xyz)
    if unknown:
        raise ValueError(f"{path}: channels with position 'n/a': {unknown}; remove them or give positions")
    return Montage(names, np.asarray(pos, dtype=np.float64).reshape(-1, 3) * unit_factor, os.path.basename(path))


def _bids_unit(path):
    """EEGCoordinateUnits from the coordsystem.json beside a BIDS electrodes.tsv, or None."""
    base = os.path.basename(path)
    if not base.endswith("electrodes.tsv"):
        return None
    sidecar = os.path.join(os.path.dirname(path), base[: -len("electrodes.tsv")] + "coordsystem.json")
    if not os.path.exists(sidecar):
        return None
    with open(sidecar, encoding="utf-8") as fh:
        meta = json.load(fh)
    unit = meta.get("EEGCoordinateUnits")
    if unit is None or str(unit).lower() == "n/a":
        return None
    length_factor(unit, what=f"{os.path.basename(sidecar)}: EEGCoordinateUnits")
    return str(unit).lower()


def _from_mne(dig, source):
    ch_pos = dig.get_positions()["ch_pos"]
    return Montage(list(ch_pos), np.array(list(ch_pos.values()), dtype=np.float64), source)


def _from_recording(path):
    """The digitized EEG positions stored in a recording MNE reads (FIF, BrainVision, EEGLAB, ...), in its
    head frame (metres)."""
    import mne

    try:
        if path.lower().endswith((".fif", ".fif.gz")):
            info = mne.io.read_info(path, verbose="error")
        else:
            info = mne.io.read_raw(path, preload=False, verbose="error").info
    except Exception as exc:  # MNE's readers raise many kinds
        raise ValueError(f"montage {path!r}: MNE cannot read this file ({exc})") from None
    dig = info.get_montage()
    eeg = set(info.ch_names[i] for i in mne.pick_types(info, eeg=True, exclude=[]))
    positions = {} if dig is None else {n: p for n, p in dig.get_positions()["ch_pos"].items()
                                        if n in eeg and np.all(np.isfinite(p))}
    if not positions:
        raise ValueError(f"montage {path!r}: the recording holds no digitized EEG positions; give a montage "
                         "(an MNE name such as fsaverage_1005, or an electrodes file)")
    return Montage(list(positions), np.array(list(positions.values())), os.path.basename(path))


def read_montage(source, unit=None, *, bads=None):
    """Read electrode positions.

    Parameters
    ----------
    source : str | path-like | mne.channels.DigMontage
        One of

        - the name of an MNE built-in montage (``mne.channels.get_builtin_montages()``,
          e.g. ``'biosemi64'``, ``'fsaverage_1005'``); positions in metres;
        - a BIDS ``*_electrodes.tsv``: the unit comes from ``EEGCoordinateUnits`` of the
          ``*_coordsystem.json`` beside it, or from ``unit``;
        - a plain CSV (comma) or TSV/TXT (tab) table ``name, x, y, z`` (header optional);
          ``unit`` is required;
        - an MNE ``DigMontage`` (e.g. from ``mne.channels.read_custom_montage`` for
          ``.elc``, ``.sfp``, ``.bvef`` files), in metres;
        - a recording MNE reads (``sub-01_raw.fif``, ...) whose digitization holds the EEG
          positions, in its head frame (give the head -> MRI transform to
          :func:`check_coregistration`).
    unit : {'m', 'cm', 'mm'}, optional
        Unit of the coordinates in a table.  Must agree with a BIDS sidecar if both exist.
    bads : sequence of str, optional
        Channels to exclude (matched ignoring case; each must exist).

    Returns
    -------
    montage : Montage
        Names and positions in metres, in the source's frame.

    Examples
    --------
    >>> m = read_montage("biosemi64")
    >>> len(m), m.positions.shape
    (64, (64, 3))
    """
    if hasattr(source, "get_positions"):
        if unit not in (None, "m"):
            raise ValueError(f"unit: MNE montages are in metres, got unit={unit!r}")
        montage = _from_mne(source, "DigMontage")
    else:
        path = os.fspath(source)
        lower = path.lower()
        if lower.endswith((".csv", ".tsv", ".txt")):
            if not os.path.exists(path):
                raise FileNotFoundError(f"montage file not found: {path}")
            sidecar_unit = _bids_unit(path)
            if sidecar_unit is not None and unit is not None and length_factor(unit) != length_factor(sidecar_unit):
                raise ValueError(
                    f"{path}: unit={unit!r} contradicts EEGCoordinateUnits={sidecar_unit!r} of its coordsystem.json"
                )
            chosen = unit if unit is not None else sidecar_unit
            if chosen is None:
                raise ValueError(
                    f"{path}: coordinate unit unknown; pass unit='m', 'cm' or 'mm' "
                    "(or put EEGCoordinateUnits in the BIDS coordsystem.json)"
                )
            montage = _read_table(path, length_factor(chosen, f"{os.path.basename(path)}: unit"))
        else:
            try:
                import mne
            except ImportError:  # pragma: no cover - mne is a dependency
                raise ValueError(f"montage {path!r}: not a table file and MNE is not installed") from None
            builtin = mne.channels.get_builtin_montages()
            if path not in builtin and os.path.isfile(path):
                return _from_recording(path).exclude(bads) if bads else _from_recording(path)
            if path not in builtin:
                raise ValueError(
                    f"montage {path!r}: not a .csv/.tsv/.txt table and not an MNE built-in montage; "
                    f"built-ins are {builtin} (for other formats, read them with MNE and pass the DigMontage)"
                )
            if unit not in (None, "m"):
                raise ValueError(f"unit: MNE built-in montages are in metres, got unit={unit!r}")
            montage = _from_mne(mne.channels.make_standard_montage(path), path)
    return montage.exclude(bads) if bads else montage
