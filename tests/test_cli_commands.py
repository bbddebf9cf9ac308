"""The cortexflow command end to end on small inputs: smooth, map, run, inspect, bench, help."""
import sys
import types

import numpy as np
import pytest

from cortexflow.app import cli
from cortexflow.io import read
from cortexflow.mesh import write_mesh
from data_synth.surfaces import icosphere, real_spherical_harmonic

R = 50.0


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    d = tmp_path_factory.mktemp("sphere")
    v, f = icosphere(3, radius=R)
    write_mesh(d / "sphere.obj", v, f)
    y = real_spherical_harmonic(1, 0, v / R)
    np.save(d / "y10.npy", np.stack([y, 2 * y], axis=0))  # (T=2, V)
    return d, v, f, y


def test_help_for_every_command(capsys):
    assert cli.main(["--help"]) == 0
    for command in ("run", "smooth", "map", "inspect", "demo"):
        assert cli.main([command, "--help"]) == 0
    text = capsys.readouterr().out
    assert "Exit codes" in text and "--fwhm" in text and "--scheduler ADDRESS" in text
    assert cli.main([]) == cli.EXIT_BAD_INPUT


def test_smooth_heat_on_a_sphere(sphere, tmp_path, capsys):
    d, v, f, y = sphere
    out = tmp_path / "smooth.h5"
    t = 250.0  # mm^2: a degree-1 harmonic on a sphere of radius R decays as exp(-2 t / R^2)
    code = cli.main(["smooth", str(d / "sphere.obj"), "--values", str(d / "y10.npy"), "--out", str(out),
                     "--flow", "heat", "--time", str(t), "--spacing", "5", "--values-unit", "a.u."])
    assert code == 0, capsys.readouterr().err
    res = read(out)
    assert res.maps["input"].data.shape == (2, len(v), 1) and res.maps["regularized"].data.shape == (2, len(v), 1)
    assert res.maps["regularized"].parameters["flow"] == "heat" and res.maps["regularized"].unit == "a.u."
    exact = np.exp(-2 * t / R**2) * np.stack([y, 2 * y])[..., None]
    err = np.abs(res.maps["regularized"].data - exact).max() / np.abs(exact).max()
    assert err < 0.02, err
    assert res.inputs["mesh"]["name"] == "sphere.obj" and len(res.inputs["values"]["sha256"]) == 64
    html = out.with_suffix(".html").read_text()
    assert "data:image/png;base64," in html and "sphere.obj" in html
    assert (tmp_path / "smooth_maps.png").stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out

    assert cli.main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "map 'regularized': 2 x 642 x 1" in text and "surface: 642 vertices" in text

    # the same command again: up to date, nothing recomputed; another time refuses to overwrite
    mtime = out.stat().st_mtime_ns
    argv = ["smooth", str(d / "sphere.obj"), "--values", str(d / "y10.npy"), "--out", str(out), "--flow", "heat",
            "--time", str(t), "--spacing", "5", "--values-unit", "a.u."]
    assert cli.main(argv) == 0 and "up to date" in capsys.readouterr().out
    assert out.stat().st_mtime_ns == mtime
    argv[argv.index("--time") + 1] = "100"
    assert cli.main(argv) == cli.EXIT_EXISTS
    assert cli.main(argv + ["--overwrite", "--quiet"]) == 0
    assert read(out).maps["regularized"].parameters["time"] == 100.0
    assert cli.main(argv + ["--overwrite", "--quiet", "--tolerance", "1e-3"]) == 0
    assert read(out).maps["regularized"].parameters["tolerance"] == 1e-3
    assert cli.main(argv + ["--overwrite", "--quiet", "--max-stages", "30"]) == 0
    assert read(out).maps["regularized"].parameters["max_stages"] == 30
    # TV's default scheme (semi-implicit) takes a tolerance too
    tv = argv + ["--overwrite", "--quiet", "--tolerance", "1e-2"]
    tv[tv.index("heat")], tv[tv.index("--time") + 1] = "tv", str(t)
    assert cli.main(tv) == 0
    assert read(out).maps["regularized"].parameters["tolerance"] == 1e-2


def test_run_synthetic_eeg_pipeline(tmp_path, capsys):
    """sensors -> synthetic EEG -> spline interpolation -> Beltrami, through a TOML file."""
    from cortexflow.pipeline.steps import load_montage
    from cortexflow.sensors import fit_sphere

    centre = fit_sphere(load_montage("fsaverage_1005").positions)[0] * 1000.0  # mm
    v, f = icosphere(3, radius=60.0, center=centre)
    write_mesh(tmp_path / "brain.obj", v, f)
    (tmp_path / "eeg.toml").write_text("""
[run]
output = "eeg.h5"
[mesh]
path = "brain.obj"
[levelset]
spacing = 6.0
[sensors]
montage = "fsaverage_1005"
channels = "biosemi64"
[synthetic]
frames = 3
dipoles = 2
[regularize]
flow = "beltrami"
beta = 1e6
time = 20.0
""")
    assert cli.main(["run", str(tmp_path / "eeg.toml"), "--quiet"]) == 0, capsys.readouterr().err
    res = read(tmp_path / "eeg.h5")
    assert list(res.maps) == ["interpolated", "truth", "regularized"]
    assert all(m.data.shape == (3, len(v), 1) for m in res.maps.values())
    assert len(res.sensors["names"]) == 64 and res.sensors["data"].shape == (3, 64)
    np.testing.assert_allclose(np.diff(res.times), 1 / 250.0)
    assert np.all(np.isfinite(res.maps["regularized"].data))
    regularized = res.maps["regularized"]
    assert regularized.attrs["coupling"] == "joint"  # the default for a recording: one run in its sensor subspace
    energy = regularized.diagnostics["energy"]  # that run's energy curve, one row per part
    assert np.all(np.isfinite(energy)) and np.all(np.diff(energy, axis=1) <= 1e-12 * np.abs(energy).max())
    assert (tmp_path / "eeg.html").exists()

    # several pipelines (e.g. subjects): all are validated before any runs
    (tmp_path / "bad.toml").write_text("[run]\noutput = 'x.h5'\n")
    assert cli.main(["run", str(tmp_path / "eeg.toml"), str(tmp_path / "bad.toml")]) == cli.EXIT_BAD_INPUT
    assert "missing section [mesh]" in capsys.readouterr().err and not (tmp_path / "x.h5").exists()
    assert cli.main(["run", str(tmp_path / "eeg.toml"), str(tmp_path / "eeg.toml")]) == 0
    assert capsys.readouterr().out.count("up to date") == 2


def test_linear_flow_is_the_operator_unless_a_rank_tolerance_asks_for_the_subspace(tmp_path):
    """Heat of a recording: the operator (V x C) by default; with a rank tolerance, the same operator applied
    to the kept part of the data, run on the subspace's r columns only."""
    from cortexflow.mesh.recording import subspace
    from cortexflow.pipeline.steps import load_montage
    from cortexflow.sensors import fit_sphere

    centre = fit_sphere(load_montage("fsaverage_1005").positions)[0] * 1000.0  # mm
    v, f = icosphere(3, radius=60.0, center=centre)
    write_mesh(tmp_path / "brain.obj", v, f)
    toml = ('[run]\noutput = "{out}"\n[mesh]\npath = "brain.obj"\n[levelset]\nspacing = 6.0\n'
            '[sensors]\nmontage = "fsaverage_1005"\nchannels = "biosemi64"\n[synthetic]\nframes = 20\n'
            'dipoles = 2\n[regularize]\nflow = "heat"\ntime = 50.0\n{extra}')
    maps = {}
    for name, extra in (("operator", ""), ("subspace", "rank_tolerance = 0.3\n")):
        (tmp_path / f"{name}.toml").write_text(toml.format(out=f"{name}.h5", extra=extra))
        assert cli.main(["run", str(tmp_path / f"{name}.toml"), "--quiet"]) == 0
        maps[name] = read(tmp_path / f"{name}.h5")
    op, sub = (maps[k].maps["regularized"] for k in ("operator", "subspace"))
    assert op.attrs["coupling"] == "operator" and op.factors["spatial"].shape == (len(v), 64)
    assert sub.attrs["coupling"] == "joint" and 1 <= sub.attrs["rank"] < 20
    X = maps["operator"].sensors["data"].T  # (C, T)
    U, S, Vt, _ = subspace(X, 0.3)
    assert len(S) == sub.attrs["rank"]
    kept = op.factors["spatial"] @ (U * S) @ Vt  # the operator on the data's kept part
    np.testing.assert_allclose(sub.data[:, :, 0].T, kept, rtol=0, atol=1e-9 * np.abs(kept).max())


def test_bench_delegates(monkeypatch):
    seen = {}
    fake = types.ModuleType("cortexflow.app.bench")
    fake.main = lambda argv: seen.setdefault("argv", argv) and 7
    monkeypatch.setitem(sys.modules, "cortexflow.app.bench", fake)
    assert cli.main(["bench", "--quick", "--json"]) == 7
    assert seen["argv"] == ["--quick", "--json"]


def test_map_array_signals(tmp_path, capsys):
    """`cortexflow map` with an array file: layout, rate, unit and channel names given on the command line."""
    from cortexflow.pipeline.steps import load_montage
    from cortexflow.sensors import fit_sphere

    montage = load_montage("fsaverage_1005")
    centre = fit_sphere(montage.positions)[0] * 1000.0
    v, f = icosphere(3, radius=60.0, center=centre)
    write_mesh(tmp_path / "brain.obj", v, f)
    names = list(load_montage("biosemi64").names)
    rng = np.random.default_rng(0)
    np.save(tmp_path / "eeg.npy", rng.normal(scale=5.0, size=(4, len(names))))  # time x channels, uV
    out = tmp_path / "eeg.h5"
    code = cli.main(["map", str(tmp_path / "brain.obj"), "--montage", "fsaverage_1005", "--signals",
                     str(tmp_path / "eeg.npy"), "--layout", "time x channels", "--sfreq", "500", "--signal-unit",
                     "uV", "--channels", ",".join(names), "--out", str(out), "--flow", "heat", "--time", "20",
                     "--spacing", "6", "--method", "idw", "--no-report", "--quiet"])
    assert code == 0, capsys.readouterr().err
    res = read(out)
    assert res.sensors["names"] == names and res.sensors["sampling_rate"] == 500.0
    np.testing.assert_allclose(res.sensors["data"], np.load(tmp_path / "eeg.npy") * 1e-6)  # stored in volts
    assert res.maps["interpolated"].parameters == {"method": "idw"}
    assert res.maps["regularized"].data.shape == (4, len(v), 1)
    assert not out.with_suffix(".html").exists()


def test_channel_costs_floor_is_the_bytes_per_node_and_channel_at_the_bandwidth():
    from cortexflow.app.bench import channel_costs

    rows = channel_costs(h=0.3, channels=(2,), repeats=1, bandwidth=1e10)
    for r in rows:
        assert r["floor_ns_per_node_channel"] == pytest.approx(1e9 * r["floor_bytes_per_node"] / 1e10 / 2)
        assert r["ratio_to_floor"] == pytest.approx(r["ns_per_node_channel"] / r["floor_ns_per_node_channel"])
