"""Pipeline TOML configuration: defaults, paths, and errors that name the key."""
import pytest

from cortexflow.pipeline import ConfigError, load_config, validate_config

GOOD = """
[run]
output = "out/result.h5"
[mesh]
path = "lh.pial.gii"
[values]
path = "thickness.npy"
[regularize]
flow = "beltrami"
beta = 2
time = 4.0
"""


def test_defaults_and_relative_paths(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text(GOOD)
    cfg = load_config(p)
    assert cfg["run"]["output"] == str((tmp_path / "out" / "result.h5").resolve())
    assert cfg["mesh"]["path"] == str((tmp_path / "lh.pial.gii").resolve())
    assert cfg["run"]["backend"] == "serial" and cfg["run"]["overwrite"] is False
    assert cfg["regularize"]["beta"] == 2 and cfg["regularize"]["fwhm"] is None
    assert cfg["levelset"]["spacing"] == 0.0 and cfg["values"]["name"] == "input"


def test_builtin_names_are_not_paths(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text(GOOD.replace('"lh.pial.gii"', '"fsaverage5:pial_left"'))
    assert load_config(p)["mesh"]["path"] == "fsaverage5:pial_left"


def _raw(**changes):
    raw = {"run": {"output": "o.h5"}, "mesh": {"path": "m.obj"}, "values": {"path": "v.npy"},
           "regularize": {"flow": "heat", "time": 1.0}}
    for dotted, value in changes.items():
        section, _, key = dotted.partition("__")
        if value is None:
            raw[section].pop(key) if key else raw.pop(section)
        else:
            raw.setdefault(section, {})[key] = value
    return raw


@pytest.mark.parametrize("changes, message", [
    ({"regularize__tme": 1.0}, "unknown key 'tme' (did you mean 'time'?)"),
    ({"regularise__flow": "heat"}, "unknown section [regularise] (did you mean 'regularize'?)"),
    ({"regularize__time": "four"}, "regularize.time: expected a number > 0.0, got 'four'"),
    ({"regularize__time": -1.0}, "regularize.time: expected a number > 0.0, got -1.0"),
    ({"regularize__time": float("nan")}, "regularize.time: expected a finite number"),
    ({"regularize__flow": "beltrammi"}, "did you mean 'beltrami'?"),
    ({"regularize__p": 3.0}, "regularize.p: expected a number >= 1.0 and <= 2.0, got 3.0"),
    ({"regularize__fwhm": 5.0}, "exactly one of 'time'"),
    ({"regularize__time": None}, "exactly one of 'time'"),
    ({"regularize__time": None, "regularize__fwhm": 5.0, "regularize__flow": "tv"}, "only meaningful for flow"),
    ({"run__backend": "mpi"}, "run.backend: expected one of 'serial', 'processes', 'dask'"),
    ({"run__overwrite": "yes"}, "run.overwrite: expected true or false"),
    ({"run__workers": 1.5}, "run.workers: expected an integer"),
    ({"run__output": None}, "run.output: missing"),
    ({"regularize": None}, "missing section [regularize]"),
    ({"values": None}, "expected exactly one input"),
    ({"sensors__montage": "biosemi64"}, "expected exactly one input"),
    ({"values": None, "sensors__montage": "biosemi64"}, "needs [signals]"),
])
def test_errors_name_the_key(changes, message):
    with pytest.raises(ConfigError) as err:
        validate_config(_raw(**changes), source="lab.toml")
    assert message in str(err.value) and str(err.value).startswith("lab.toml")


def test_bool_is_not_a_number():
    with pytest.raises(ConfigError, match="expected a number"):
        validate_config(_raw(regularize__time=True))


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such pipeline file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\noutput = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(binary)


def _eeg(**regularize):
    return {"run": {"output": "o.h5"}, "mesh": {"path": "fsaverage5:pial"},
            "sensors": {"montage": "fsaverage_1005"}, "synthetic": {"frames": 4},
            "regularize": {"flow": "beltrami", "time": 1.0, **regularize}}


def test_coupling_defaults_and_rules(tmp_path):
    assert validate_config(_eeg())["regularize"]["coupling"] == "joint"
    assert validate_config(_raw())["regularize"]["coupling"] == "frame"
    assert validate_config(_eeg(coupling="frame", constraint="unit"))["regularize"]["constraint"] == "unit"
    with pytest.raises(ConfigError, match="regularize.constraint: a value constraint acts on every frame alone"):
        validate_config(_eeg(constraint="unit"))
    with pytest.raises(ConfigError, match="'joint' regularizes a recording in its sensor subspace and needs "):
        validate_config({**_raw(), "regularize": {"flow": "heat", "time": 1.0, "coupling": "joint"}})
    with pytest.raises(ConfigError, match=r"regularize.rank_tolerance: expected a number >= 0.0 and <= 1.0"):
        validate_config(_eeg(rank_tolerance=1.5))
    assert validate_config(_eeg(tolerance=1e-3))["regularize"]["tolerance"] == 1e-3
    with pytest.raises(ConfigError, match=r"regularize.tolerance: expected a number > 0.0"):
        validate_config(_eeg(tolerance=0))
    with pytest.raises(ConfigError, match=r"run.dtype: expected one of 'float64', 'float32', got 'float16'"):
        validate_config({**_eeg(), "run": {"output": "o.h5", "dtype": "float16"}})


def test_two_mesh_files_resolve_relative_to_the_pipeline(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text(GOOD.replace('path = "lh.pial.gii"', 'path = ["lh.pial", "rh.pial"]'))
    assert load_config(p)["mesh"]["path"] == [str((tmp_path / n).resolve()) for n in ("lh.pial", "rh.pial")]
