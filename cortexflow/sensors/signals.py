"""EEG signals: (channels x time) arrays in volts with their sampling frequency.

Every reader returns a :class:`Signals` whose ``data`` has shape
``(n_channels, n_times)`` (MNE's orientation) and is in **volts**.
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field

import numpy as np

from ..utils import Registry, voltage_factor

__all__ = ["Signals", "read_signals", "align", "LAYOUTS"]

#: orientations of a signals array in a file
LAYOUTS = Registry("layout", [
    ("channels x time", None, "one row per channel (MNE's orientation)"),
    ("time x channels", None, "one row per sample"),
])
# Robust EEG amplitudes in volts outside this range mean a mislabelled unit.
_PLAUSIBLE_VOLTS = (1e-10, 0.5)


@dataclass(frozen=True)
class Signals:
    """EEG data.

    Parameters
    ----------
    data : ndarray, shape (n_channels, n_times)
        Potentials in volts.
    sfreq : float
        Sampling frequency in Hz.
    ch_names : sequence of str
        Channel names (unique ignoring case).
    tmin : float
        Time of the first sample in seconds.
    bads : sequence of str
        Channels marked bad (kept in ``data``, dropped by :func:`align`).
    source : str
        Where the data came from, used in messages.
    """

    data: np.ndarray
    sfreq: float
    ch_names: tuple
    tmin: float = 0.0
    bads: tuple = ()
    source: str = field(default="")

    def __post_init__(self):
        where = self.source or "signals"
        data = np.asarray(self.data, dtype=np.float64)
        if data.ndim != 2:
            raise ValueError(f"{where}: data must be 2-D (n_channels, n_times), got shape {data.shape}")
        names = tuple(str(n).strip() for n in self.ch_names)
        if len(names) != data.shape[0]:
            raise ValueError(
                f"{where}: {len(names)} channel names for {data.shape[0]} channels in the data "
                f"(data shape {data.shape}, channels x time)"
            )
        lower = [n.lower() for n in names]
        dup = sorted({n for n in names if lower.count(n.lower()) > 1})
        if dup:
            raise ValueError(f"{where}: duplicate channel names (ignoring case): {dup}")
        unknown = [b for b in self.bads if str(b).strip().lower() not in lower]
        if unknown:
            raise ValueError(f"{where}: bad channels not in the data: {unknown}")
        if not (np.isfinite(self.sfreq) and self.sfreq > 0):
            raise ValueError(f"{where}: sfreq must be a positive number of Hz, got {self.sfreq!r}")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "ch_names", names)
        object.__setattr__(self, "bads", tuple(str(b).strip() for b in self.bads))
        object.__setattr__(self, "sfreq", float(self.sfreq))
        object.__setattr__(self, "tmin", float(self.tmin))

    @property
    def times(self):
        """Sample times in seconds, shape (n_times,)."""
        return self.tmin + np.arange(self.data.shape[1]) / self.sfreq

    @property
    def good(self):
        """Boolean mask of channels not marked bad."""
        bads = {b.lower() for b in self.bads}
        return np.array([n.lower() not in bads for n in self.ch_names])


def _read_csv(path, layout):
    delimiter = "," if path.lower().endswith(".csv") else "\t"
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = [r for r in csv.reader(fh, delimiter=delimiter) if r]
    if not rows:
        raise ValueError(f"{path}: empty file")

    def numeric(cells):
        try:
            [float(c) for c in cells]
            return True
        except ValueError:
            return False

    names = None
    if layout == "time x channels" and not numeric(rows[0]):
        names, rows = [c.strip() for c in rows[0]], rows[1:]
    elif layout == "channels x time" and rows and not numeric(rows[0][:1]):
        names, rows = [r[0].strip() for r in rows], [r[1:] for r in rows]
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise ValueError(f"{path}: rows have different numbers of fields: {sorted(widths)}")
    try:
        data = np.array([[float(c) for c in r] for r in rows], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: non-numeric value in the data ({err})") from None
    return data, names


def _read_hdf5(path, dataset):
    import h5py

    with h5py.File(path, "r") as fh:
        if dataset is None:
            found = []
            fh.visititems(lambda name, obj: found.append(name)
                          if isinstance(obj, h5py.Dataset) and obj.ndim == 2 else None)
            if len(found) != 1:
                raise ValueError(f"{path}: pass dataset=...; 2-D datasets in the file: {found}")
            dataset = found[0]
        if dataset not in fh:
            raise ValueError(f"{path}: no dataset {dataset!r}")
        dset = fh[dataset]
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in dset.attrs.items()}
        names = attrs.get("ch_names")
        if names is not None:
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in np.atleast_1d(names)]
        return _real(dset[()], f"{path}: {dataset}"), names, attrs


def _from_mne(inst, source, epochs):
    import mne

    picks = mne.pick_types(inst.info, eeg=True, exclude=[])
    if len(picks) == 0:
        raise ValueError(f"{source}: no EEG channels")
    names = [inst.ch_names[i] for i in picks]
    if isinstance(inst, mne.BaseEpochs):
        data = inst.get_data(picks=picks)
        if epochs == "average":
            data = data.mean(axis=0)
        elif epochs == "concatenate":
            data = np.concatenate(list(data), axis=1)
        else:
            raise ValueError(f"{source}: epoched data; pass epochs='average' or 'concatenate', got {epochs!r}")
    else:
        data = inst.get_data(picks=picks)
    bads = [b for b in inst.info["bads"] if b in names]
    return Signals(data, inst.info["sfreq"], names, float(inst.times[0]), bads, source)


def _read_mne_file(path, epochs, condition):
    import mne

    lower = path.lower()
    if lower.endswith(("-ave.fif", "_ave.fif", "-ave.fif.gz", "_ave.fif.gz")):
        evokeds = mne.read_evokeds(path, verbose="error")
        if condition is None:
            if len(evokeds) != 1:
                raise ValueError(
                    f"{path}: {len(evokeds)} evoked conditions {[e.comment for e in evokeds]}; pass condition=..."
                )
            condition = 0
        inst = evokeds[condition] if isinstance(condition, int) else [e for e in evokeds if e.comment == condition]
        if isinstance(inst, list):
            if not inst:
                raise ValueError(f"{path}: no condition {condition!r}; have {[e.comment for e in evokeds]}")
            inst = inst[0]
    elif lower.endswith(("-epo.fif", "_epo.fif", "-epo.fif.gz", "_epo.fif.gz")):
        inst = mne.read_epochs(path, preload=True, verbose="error")
    else:
        try:
            inst = mne.io.read_raw(path, preload=True, verbose="error")
        except ValueError as err:
            raise ValueError(f"{path}: MNE cannot read this file as raw data ({err})") from None
    return _from_mne(inst, os.path.basename(path), epochs)


def _window(signals, tmin, tmax):
    times = signals.times
    lo = times[0] if tmin is None else tmin
    hi = times[-1] if tmax is None else tmax
    eps = 1e-6 / signals.sfreq  # round-off of the time axis, not a fraction of a sample
    keep = (times >= lo - eps) & (times <= hi + eps)
    if lo > hi or not keep.any():
        raise ValueError(
            f"{signals.source}: time window [{lo}, {hi}] s selects no samples; "
            f"data span [{times[0]:.6g}, {times[-1]:.6g}] s"
        )
    first = int(np.argmax(keep))
    return Signals(signals.data[:, keep], signals.sfreq, signals.ch_names, times[first], signals.bads, signals.source)


def _check_values(signals, unit_checked):
    good = signals.good
    data = signals.data[good]
    finite = np.isfinite(data)
    if not finite.all():
        bad_rows = np.flatnonzero(~finite.all(axis=1))
        names = [signals.ch_names[i] for i in np.flatnonzero(good)[bad_rows]]
        first = int(np.argmax(~finite.all(axis=0)))
        raise ValueError(
            f"{signals.source}: NaN or infinite values in channel(s) {names} "
            f"(first at sample {first}, t = {signals.times[first]:.6g} s); mark them bad or clean the data"
        )
    if unit_checked and data.size:
        amp = np.percentile(np.abs(data - np.median(data, axis=1, keepdims=True)), 99)
        low, high = _PLAUSIBLE_VOLTS
        if amp > 0 and not (low <= amp <= high):
            raise ValueError(
                f"{signals.source}: after conversion to volts the 99th-percentile amplitude is {amp:.3g} V, "
                f"outside the plausible EEG range [{low:g}, {high:g}] V: wrong unit? "
                "(pass the right unit, or check_amplitude=False)"
            )


def read_signals(
    source,
    sfreq=None,
    unit=None,
    layout=None,
    *,
    ch_names=None,
    dataset=None,
    tmin=None,
    tmax=None,
    average_reference=False,
    bads=None,
    epochs=None,
    condition=None,
    check_amplitude=True,
):
    """Read EEG signals into volts, channels x time.

    Parameters
    ----------
    source : str | path-like | ndarray | mne.io.Raw | mne.Evoked | mne.Epochs
        An array, an ``.npy``, ``.csv``/``.tsv`` or ``.h5``/``.hdf5`` file, an MNE object,
        or any file MNE reads (FIF raw/``-ave``/``-epo``, EDF, BDF, BrainVision ``.vhdr``,
        EEGLAB ``.set``, ...).
    sfreq : float
        Sampling frequency in Hz (required for arrays unless an HDF5 attribute ``sfreq``
        gives it; ignored for MNE sources, which carry it).
    unit : {'V', 'mV', 'uV', 'µV', 'nV'}
        Unit of an array (required unless an HDF5 attribute ``unit`` gives it).
    layout : {'channels x time', 'time x channels'}
        Orientation of an array (required unless an HDF5 attribute ``layout`` gives it).
    ch_names : sequence of str, optional
        Channel names for arrays without them (a CSV header, first CSV column for
        'channels x time', or the HDF5 attribute ``ch_names`` supply them otherwise).
    dataset : str, optional
        HDF5 dataset path; needed when the file holds more than one 2-D dataset.
    tmin, tmax : float, optional
        Time window in seconds (inclusive), on the source's time axis (arrays start at 0).
    average_reference : bool
        Subtract the mean of the good channels at every sample.
    bads : sequence of str, optional
        Channels to mark bad, added to those the source marks.
    epochs : {'average', 'concatenate'}, optional
        Required for epoched MNE data.
    condition : int | str, optional
        Which evoked condition of a ``-ave.fif`` file holding several.
    check_amplitude : bool
        Refuse data whose amplitude in volts is implausible for EEG (a wrong ``unit``).

    Returns
    -------
    signals : Signals
        ``data`` of shape (n_channels, n_times) in volts.
    """
    if not isinstance(source, np.ndarray) and hasattr(source, "info") and hasattr(source, "get_data"):
        signals, from_mne = _from_mne(source, type(source).__name__, epochs), True
    elif not isinstance(source, np.ndarray) and not os.fspath(source).lower().endswith(_ARRAY_SUFFIXES):
        path = os.fspath(source)
        if not os.path.exists(path):
            raise FileNotFoundError(f"signal file not found: {path}")
        signals, from_mne = _read_mne_file(path, epochs, condition), True
    else:
        signals, from_mne = _read_array(source, sfreq, unit, layout, ch_names, dataset), False
    if from_mne and unit not in (None, "V"):
        raise ValueError(f"{signals.source}: MNE data are in volts; got unit={unit!r}")
    given = [k for k, v in (("sfreq", sfreq), ("layout", layout), ("ch_names", ch_names), ("dataset", dataset))
             if v is not None]
    if from_mne and given:
        raise ValueError(f"{signals.source}: {', '.join(given)} describe array files; this file carries its own "
                         f"sampling rate, orientation and channel names (the setting would be ignored): remove it")
    if bads:
        signals = Signals(signals.data, signals.sfreq, signals.ch_names, signals.tmin,
                          tuple(signals.bads) + tuple(b for b in bads if b not in signals.bads), signals.source)
    if tmin is not None or tmax is not None:
        signals = _window(signals, tmin, tmax)
    _check_values(signals, check_amplitude and not from_mne)
    if average_reference:
        good = signals.good
        data = signals.data - signals.data[good].mean(axis=0, keepdims=True)
        signals = Signals(data, signals.sfreq, signals.ch_names, signals.tmin, signals.bads, signals.source)
    return signals


_ARRAY_SUFFIXES = (".npy", ".csv", ".tsv", ".h5", ".hdf5")


def _real(data, where):
    data = np.asarray(data)
    if np.iscomplexobj(data):
        raise ValueError(f"{where}: complex values (dtype {data.dtype}); EEG potentials are real")
    return data.astype(np.float64)


def _read_array(source, sfreq, unit, layout, ch_names, dataset):
    """Signals from an array or an array file (NPY, CSV/TSV, HDF5), with what the caller says of it.

    HDF5 attributes ``layout``, ``sfreq``, ``unit``, ``ch_names`` stand in for arguments not given.
    """
    path = "array" if isinstance(source, np.ndarray) else os.fspath(source)
    lower = path.lower()
    names, attrs = None, {}
    if isinstance(source, np.ndarray):
        data = _real(source, path)
    elif not os.path.exists(path):
        raise FileNotFoundError(f"signal file not found: {path}")
    if lower.endswith((".h5", ".hdf5")):
        data, names, attrs = _read_hdf5(path, dataset)
    layout = layout if layout is not None else attrs.get("layout")
    sfreq = sfreq if sfreq is not None else attrs.get("sfreq")
    unit = unit if unit is not None else attrs.get("unit")
    where = os.path.basename(path)
    if layout not in LAYOUTS:
        raise ValueError(f"{where}: layout must be 'channels x time' or 'time x channels', got {layout!r}")
    if sfreq is None:
        raise ValueError(f"{where}: sampling frequency unknown; pass sfreq (Hz)")
    factor = voltage_factor(unit, f"{where}: unit")
    if lower.endswith(".npy"):
        data = _real(np.load(path, allow_pickle=False), where)
    elif lower.endswith((".csv", ".tsv")):
        data, names = _read_csv(path, layout)
    if data.ndim != 2:
        raise ValueError(f"{where}: data must be 2-D, got shape {data.shape}")
    if layout == "time x channels":
        data = data.T
    if ch_names is not None:
        if names is not None and [n.lower() for n in names] != [str(n).lower() for n in ch_names]:
            raise ValueError(f"{where}: ch_names differ from the names stored in the file: {names}")
        names = list(ch_names)
    if names is None:
        raise ValueError(f"{where}: no channel names in the file; pass ch_names ({data.shape[0]} channels)")
    if len(names) != data.shape[0]:
        raise ValueError(
            f"{where}: {len(names)} channel names but the data have {data.shape[0]} channels "
            f"(shape {data.shape} read as {layout!r}); check layout or ch_names"
        )
    return Signals(data * factor, sfreq, names, 0.0, (), where)


def align(montage, signals, *, bads=None, extra="ignore"):
    """Keep the good channels of ``signals`` and order the montage like them.

    Parameters
    ----------
    montage : Montage
    signals : Signals
    bads : sequence of str, optional
        More channels to exclude.
    extra : {'ignore', 'raise'}
        Whether montage channels absent from the signals are an error.

    Returns
    -------
    montage : Montage
        Positions of the kept channels, in the signals' order.
    signals : Signals
        The kept channels only.
    """
    if bads:
        signals = Signals(signals.data, signals.sfreq, signals.ch_names, signals.tmin,
                          tuple(signals.bads) + tuple(bads), signals.source)
    good = signals.good
    names = [n for n, g in zip(signals.ch_names, good) if g]
    picked = montage.pick(names, extra="ignore")
    if extra == "raise":
        have = {n.lower() for n in signals.ch_names}
        left = [n for n in montage.names if n.lower() not in have]
        if left:
            raise ValueError(f"montage {montage.source!r}: channels absent from {signals.source!r}: {left}")
    kept = Signals(signals.data[good], signals.sfreq, names, signals.tmin, (), signals.source)
    return picked, kept
