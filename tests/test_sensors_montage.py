import json

import numpy as np
import pytest

from cortexflow.sensors import Montage, read_montage


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_builtin_montage_in_metres():
    m = read_montage("biosemi64")
    assert len(m) == 64 and m.positions.shape == (64, 3)
    radius = np.linalg.norm(m.positions, axis=1)
    assert 0.05 < radius.mean() < 0.15  # metres, head-sized


def test_unknown_builtin_lists_builtins():
    with pytest.raises(ValueError, match="biosemi64"):
        read_montage("not_a_montage")


def test_csv_with_unit_and_header(tmp_path):
    f = _write(tmp_path / "pos.csv", "name,x,y,z\nCz,0,0,95\nFz,0,60,70\nPz,0,-60,70\nT7,-90,0,0\n")
    m = read_montage(f, unit="mm")
    np.testing.assert_allclose(m.positions[0], [0, 0, 0.095])
    assert m.names == ("Cz", "Fz", "Pz", "T7")


def test_table_without_unit_is_refused(tmp_path):
    f = _write(tmp_path / "pos.tsv", "Cz\t0\t0\t95\n")
    with pytest.raises(ValueError, match="unit"):
        read_montage(f)
    with pytest.raises(ValueError, match=r"pos.tsv: unit must be one of 'm', 'cm', 'mm', 'um', got 'inch'"):
        read_montage(f, unit="inch")


def test_bids_electrodes_unit_from_coordsystem(tmp_path):
    tsv = _write(tmp_path / "sub-01_electrodes.tsv",
                 "name\tx\ty\tz\ttype\nCz\t0\t0\t9.5\tcup\nFz\t0\t6\t7\tcup\n")
    _write(tmp_path / "sub-01_coordsystem.json", json.dumps({"EEGCoordinateUnits": "cm"}))
    m = read_montage(tsv)
    np.testing.assert_allclose(m.positions[0], [0, 0, 0.095])
    with pytest.raises(ValueError, match="contradicts EEGCoordinateUnits"):
        read_montage(tsv, unit="mm")


def test_bids_na_positions_are_listed(tmp_path):
    tsv = _write(tmp_path / "sub-01_electrodes.tsv", "name\tx\ty\tz\nCz\t0\t0\t0.1\nREF\tn/a\tn/a\tn/a\n")
    with pytest.raises(ValueError, match=r"'n/a'.*REF"):
        read_montage(tsv, unit="m")


def test_bad_number_names_file_and_line(tmp_path):
    f = _write(tmp_path / "pos.csv", "name,x,y,z\nCz,0,0,oops\n")
    with pytest.raises(ValueError, match=r"pos.csv: line 2 \('Cz'\)"):
        read_montage(f, unit="m")


def test_case_insensitive_pick_and_errors():
    m = read_montage("biosemi64")
    picked = m.pick(["cz", "FPZ", "oz"])
    assert picked.names == ("cz", "FPZ", "oz")
    np.testing.assert_array_equal(picked.positions[0], m.positions[m.names.index("Cz")])
    with pytest.raises(ValueError, match=r"no position.*\['XX1', 'Q7'\]"):
        m.pick(["Cz", "XX1", "Q7"])
    with pytest.raises(ValueError, match=r"duplicate.*\['cz'\]"):
        m.pick(["Cz", "cz"])
    with pytest.raises(ValueError, match="extra channels"):
        m.pick(["Cz"], extra="raise")


def test_duplicate_names_in_a_file_are_listed(tmp_path):
    f = _write(tmp_path / "pos.csv", "Cz,0,0,1\ncz,0,1,0\nFz,1,0,0\n")
    with pytest.raises(ValueError, match=r"duplicate.*cz"):
        read_montage(f, unit="m")


def test_bads_are_excluded_and_must_exist():
    m = read_montage("biosemi64", bads=["cz", "Oz"])
    assert len(m) == 62 and "Cz" not in m.names
    with pytest.raises(ValueError, match="bad channels"):
        read_montage("biosemi64", bads=["nope"])


def test_montage_validates_shape():
    with pytest.raises(ValueError, match=r"shape \(n_channels, 3\)"):
        Montage(["a"], np.zeros((1, 2)))
    with pytest.raises(ValueError, match="finite"):
        Montage(["a", "b"], [[0, 0, np.nan], [0, 0, 1]])


def test_dig_montage_object():
    mne = pytest.importorskip("mne")
    dig = mne.channels.make_standard_montage("easycap-M1")
    m = read_montage(dig)
    assert len(m) == len(dig.ch_names)
    np.testing.assert_allclose(m.positions, read_montage("easycap-M1").positions)
    with pytest.raises(ValueError, match="metres"):
        read_montage(dig, unit="mm")
