import h5py
import numpy as np
import pytest

from cortexflow.sensors import Signals, align, read_montage, read_signals

NAMES = ["Fz", "Cz", "Pz", "Oz"]


@pytest.fixture
def data_uv():
    rng = np.random.default_rng(0)
    return 20.0 * rng.standard_normal((4, 100))  # µV, channels x time


def test_npy_both_layouts_same_volts(tmp_path, data_uv):
    np.save(tmp_path / "ct.npy", data_uv)
    np.save(tmp_path / "tc.npy", data_uv.T)
    a = read_signals(tmp_path / "ct.npy", 100.0, "uV", "channels x time", ch_names=NAMES)
    b = read_signals(tmp_path / "tc.npy", 100.0, "µV", "time x channels", ch_names=NAMES)
    np.testing.assert_allclose(a.data, data_uv * 1e-6)
    np.testing.assert_array_equal(a.data, b.data)
    assert a.times[-1] == pytest.approx(0.99)


def test_layout_must_be_explicit(tmp_path, data_uv):
    np.save(tmp_path / "x.npy", data_uv)
    with pytest.raises(ValueError, match="layout must be"):
        read_signals(tmp_path / "x.npy", 100.0, "uV", ch_names=NAMES)


def test_csv_header_names(tmp_path, data_uv):
    lines = [",".join(NAMES)] + [",".join(f"{v:.6f}" for v in row) for row in data_uv.T]
    (tmp_path / "s.csv").write_text("\n".join(lines))
    s = read_signals(tmp_path / "s.csv", 250.0, "uV", "time x channels")
    assert s.ch_names == tuple(NAMES)
    np.testing.assert_allclose(s.data, data_uv * 1e-6, atol=1e-12)


def test_hdf5_attributes(tmp_path, data_uv):
    with h5py.File(tmp_path / "s.h5", "w") as fh:
        d = fh.create_dataset("eeg/data", data=data_uv * 1e-3)  # mV
        d.attrs.update(sfreq=500.0, unit="mV", layout="channels x time", ch_names=NAMES)
        fh.create_dataset("other", data=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="pass dataset"):
        read_signals(tmp_path / "s.h5")
    s = read_signals(tmp_path / "s.h5", dataset="eeg/data")
    assert s.sfreq == 500.0
    np.testing.assert_allclose(s.data, data_uv * 1e-6)


def test_mismatched_counts(tmp_path, data_uv):
    np.save(tmp_path / "x.npy", data_uv)
    with pytest.raises(ValueError, match=r"x.npy: 3 channel names but the data have 4 channels"):
        read_signals(tmp_path / "x.npy", 100.0, "uV", "channels x time", ch_names=NAMES[:3])


def test_nan_is_refused_with_channel_and_sample(tmp_path, data_uv):
    data_uv[2, 17] = np.nan
    np.save(tmp_path / "x.npy", data_uv)
    with pytest.raises(ValueError, match=r"x.npy: NaN.*\['Pz'\].*sample 17"):
        read_signals(tmp_path / "x.npy", 100.0, "uV", "channels x time", ch_names=NAMES)
    # a NaN channel marked bad is tolerated: it is excluded downstream
    s = read_signals(tmp_path / "x.npy", 100.0, "uV", "channels x time", ch_names=NAMES, bads=["pz"])
    assert s.bads == ("pz",)


def test_wrong_units(tmp_path, data_uv):
    np.save(tmp_path / "x.npy", data_uv)
    with pytest.raises(ValueError, match="unit must be one of"):
        read_signals(tmp_path / "x.npy", 100.0, "microvolt", "channels x time", ch_names=NAMES)
    with pytest.raises(ValueError, match=r"amplitude is .* V.*wrong unit"):
        read_signals(tmp_path / "x.npy", 100.0, "V", "channels x time", ch_names=NAMES)


def test_window_and_average_reference(data_uv):
    s = read_signals(data_uv, 100.0, "uV", "channels x time", ch_names=NAMES, tmin=0.1, tmax=0.195,
                     average_reference=True, bads=["Oz"])
    assert s.data.shape == (4, 10) and s.tmin == pytest.approx(0.1)
    np.testing.assert_allclose(s.data[:3].mean(axis=0), 0, atol=1e-18)
    with pytest.raises(ValueError, match="selects no samples"):
        read_signals(data_uv, 100.0, "uV", "channels x time", ch_names=NAMES, tmin=5.0)


def _raw(data_uv):
    mne = pytest.importorskip("mne")
    info = mne.create_info(NAMES + ["STI"], 100.0, ["eeg"] * 4 + ["stim"])
    raw = mne.io.RawArray(np.vstack([data_uv * 1e-6, np.zeros((1, data_uv.shape[1]))]), info, verbose="error")
    raw.info["bads"] = ["Oz"]
    return raw


def test_mne_objects_and_files(tmp_path, data_uv):
    mne = pytest.importorskip("mne")
    raw = _raw(data_uv)
    s = read_signals(raw)
    assert s.ch_names == tuple(NAMES) and s.bads == ("Oz",) and s.sfreq == 100.0
    np.testing.assert_allclose(s.data, data_uv * 1e-6)
    raw.save(tmp_path / "x_raw.fif", verbose="error")
    np.testing.assert_allclose(read_signals(tmp_path / "x_raw.fif").data, s.data, rtol=1e-6)
    epochs = mne.make_fixed_length_epochs(raw, duration=0.5, preload=True, verbose="error")
    with pytest.raises(ValueError, match="epochs='average' or 'concatenate'"):
        read_signals(epochs)
    assert read_signals(epochs, epochs="concatenate").data.shape == (4, 100)
    evoked = epochs.average(picks="all")
    evoked.save(tmp_path / "x-ave.fif", verbose="error")
    np.testing.assert_allclose(read_signals(tmp_path / "x-ave.fif").data, read_signals(epochs, epochs="average").data,
                               rtol=1e-6)
    with pytest.raises(ValueError, match="MNE data are in volts"):
        read_signals(raw, unit="uV")


def test_align_orders_montage_and_drops_bads(data_uv):
    s = read_signals(data_uv, 100.0, "uV", "channels x time", ch_names=["fz", "CZ", "pz", "oz"], bads=["CZ"])
    m, kept = align(read_montage("biosemi64"), s)
    assert m.names == ("fz", "pz", "oz") and kept.data.shape == (3, 100)
    s2 = Signals(s.data, 100.0, ["fz", "CZ", "pz", "X9"])
    with pytest.raises(ValueError, match=r"no position.*\['X9'\]"):
        align(read_montage("biosemi64"), s2)
    with pytest.raises(ValueError, match="duplicate"):
        Signals(s.data, 100.0, ["fz", "FZ", "pz", "oz"])


def _write_edf(path, data_uv, sfreq, names):
    """Minimal EDF (one-second records, int16, physical unit uV)."""
    n_ch, n_t = data_uv.shape
    per_rec = int(sfreq)
    n_rec = n_t // per_rec
    pmin, pmax, dmin, dmax = -1000.0, 1000.0, -32768, 32767

    def field(value, width):
        return str(value).ljust(width)[:width].encode("ascii")

    head = (field(0, 8) + field("X X X X", 80) + field("Startdate X X X X", 80) + field("01.01.20", 8)
            + field("00.00.00", 8) + field(256 * (n_ch + 1), 8) + field("", 44) + field(n_rec, 8)
            + field(1, 8) + field(n_ch, 4))
    for width, values in [(16, [f"EEG {n}" for n in names]), (80, [""] * n_ch), (8, ["uV"] * n_ch),
                          (8, [pmin] * n_ch), (8, [pmax] * n_ch), (8, [dmin] * n_ch), (8, [dmax] * n_ch),
                          (80, [""] * n_ch), (8, [per_rec] * n_ch), (32, [""] * n_ch)]:
        head += b"".join(field(v, width) for v in values)
    digital = np.round((data_uv - pmin) * (dmax - dmin) / (pmax - pmin) + dmin).astype("<i2")
    records = digital[:, : n_rec * per_rec].reshape(n_ch, n_rec, per_rec).transpose(1, 0, 2)
    path.write_bytes(head + records.tobytes())
    step = (pmax - pmin) / (dmax - dmin)
    return (digital.astype(float) - dmin) * step + pmin  # the values the file holds


def test_edf_through_mne(tmp_path, data_uv):
    pytest.importorskip("mne")
    held = _write_edf(tmp_path / "x.edf", data_uv, 50.0, NAMES)
    s = read_signals(tmp_path / "x.edf")
    assert s.sfreq == 50.0 and [n.split()[-1] for n in s.ch_names] == NAMES
    np.testing.assert_allclose(s.data, held * 1e-6, atol=1e-9)


def test_settings_a_file_would_ignore_are_errors(tmp_path, data_uv):
    pytest.importorskip("mne")
    raw = _raw(data_uv)
    raw.save(tmp_path / "x_raw.fif", verbose="error")
    for setting in ({"sfreq": 250.0}, {"layout": "channels x time"}, {"ch_names": NAMES}):
        with pytest.raises(ValueError, match=f"{next(iter(setting))} describe array files"):
            read_signals(tmp_path / "x_raw.fif", **setting)


def test_complex_signals_are_refused(tmp_path, data_uv):
    np.save(tmp_path / "c.npy", data_uv * (1 + 1j))
    with pytest.raises(ValueError, match="complex values"):
        read_signals(tmp_path / "c.npy", 100.0, "uV", "channels x time", ch_names=NAMES)
