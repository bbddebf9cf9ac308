"""Bad inputs: each gives a clear message, a non-zero exit code and leaves no output behind.

The table here is the one in docs/bad-inputs.md.
"""
import h5py
import numpy as np
import pytest

from cortexflow.app import cli
from cortexflow.mesh import write_mesh
from data_synth.surfaces import icosphere, real_spherical_harmonic


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    v, f = icosphere(2, radius=50.0)
    write_mesh(d / "sphere.obj", v, f)
    write_mesh(d / "open.obj", v, f[:-3])  # three triangles missing: a hole
    (d / "garbage.ply").write_bytes(b"ply\nthis is not a mesh\x00\x01")
    (d / "mesh.xyz").write_text("1 2 3\n")
    np.save(d / "values.npy", real_spherical_harmonic(1, 0, v / 50.0))
    np.save(d / "short.npy", np.zeros(len(v) - 1))
    nan = real_spherical_harmonic(1, 0, v / 50.0)
    nan[5] = np.nan
    np.save(d / "nan.npy", nan)
    (d / "not.h5").write_bytes(b"plain text, not HDF5")
    with h5py.File(d / "other.h5", "w") as h:
        h["x"] = np.arange(3)
    np.save(d / "eeg.npy", np.zeros((3, 10)))
    y = real_spherical_harmonic(1, 0, v / 50.0)
    np.save(d / "vec.npy", np.stack([y, 2 * y, 3 * y], axis=1))  # (V, 3): 3 channels, or 3 frames?
    np.save(d / "square.npy", np.outer(y, y))  # (V, V)
    np.save(d / "complex.npy", y * (1 + 1j))
    np.save(d / "metres.npy", y)
    write_mesh(d / "metres.obj", v / 1000.0, f)  # the sphere in metres, to be read as mm
    from cortexflow.io import Writer

    w = Writer(d / "good.h5", key="k", config={})
    w.create_map("m", 2, 162, 1)
    w.mark_ready()
    for i in range(2):
        w.write_frame("m", i, np.zeros((162, 1)))
    w.finish()
    data = (d / "good.h5").read_bytes()
    (d / "truncated.h5").write_bytes(data[: len(data) // 2])
    with h5py.File(d / "linked.h5", "w") as h:
        h.attrs["format"], h.attrs["format_version"] = "cortexflow", "1.1"
        h["maps"] = h5py.ExternalLink(str(d / "good.h5"), "/maps")
    (d / "good.h5").unlink()
    return d


SMOOTH = ["smooth", "{in}/sphere.obj", "--values", "{in}/values.npy", "--out", "{out}/r.h5", "--flow", "heat",
          "--time", "10", "--spacing", "8", "--no-report", "--quiet"]


def _smooth(**replace):
    """SMOOTH with option values replaced (None: the option removed)."""
    args = list(SMOOTH)
    for old, new in replace.items():
        if new is None:
            i = args.index(f"--{old}")
            del args[i:i + 2]
        else:
            args[args.index(f"--{old}") + 1] = new
    return args


TOML = """[run]
output = "{out}/r.h5"
report = false
[mesh]
path = "{in}/sphere.obj"
[levelset]
spacing = 8.0
[values]
path = "{in}/values.npy"
[regularize]
flow = "heat"
time = 10.0
"""

# (id, argv or ("toml", text), expected exit code, expected text in the message)
CASES = [
    ("mesh missing", [a.replace("sphere.obj", "nope.obj") for a in SMOOTH], 2, "no such mesh file"),
    ("mesh unreadable", [a.replace("sphere.obj", "garbage.ply") for a in SMOOTH], 2, "could not be read"),
    ("mesh format unknown", [a.replace("sphere.obj", "mesh.xyz") for a in SMOOTH], 2, "unknown mesh format"),
    ("mesh open", [a.replace("sphere.obj", "open.obj") for a in SMOOTH], 2, "boundary"),
    ("values missing", [a.replace("values.npy", "nope.npy") for a in SMOOTH], 2, "no such data file"),
    ("values wrong length", [a.replace("values.npy", "short.npy") for a in SMOOTH], 2, "no axis of length 162"),
    ("values NaN", [a.replace("values.npy", "nan.npy") for a in SMOOTH], 2, "NaN or infinite"),
    ("time negative", _smooth(time="-1"), 2, "argument --time: expected a number > 0.0, got -1"),
    ("time not a number", _smooth(time="four"), 2, "argument --time: expected a number, got 'four'"),
    ("flow unknown", _smooth(flow="diffuse"), 2, "argument --flow: invalid choice: 'diffuse'"),
    ("p out of range", _smooth() + ["--p", "3"], 2, "argument --p: expected a number <= 2.0, got 3"),
    ("beta zero", _smooth() + ["--beta", "0"], 2, "argument --beta: expected a number > 0.0, got 0"),
    ("fwhm with beltrami", _smooth(time=None, flow="beltrami") + ["--fwhm", "5"], 2,
     "only meaningful for flow = 'heat'"),
    ("time and fwhm", _smooth() + ["--fwhm", "5"], 2, "not allowed with argument --time"),
    ("output dir missing", [a.replace("{out}/r.h5", "{out}/no/such/dir/r.h5") for a in SMOOTH], 2,
     "does not exist"),
    ("spacing too coarse", _smooth(spacing="500"), 2, "spacing"),
    ("pipeline missing", ["run", "{in}/nope.toml"], 2, "no such pipeline file"),
    ("pipeline not TOML", ("toml", "[run\noutput = 1\n"), 2, "not valid TOML"),
    ("pipeline key typo", ("toml", TOML.replace("time = 10.0", "tme = 10.0")), 2,
     "unknown key 'tme' (did you mean 'time'?)"),
    ("pipeline wrong type", ("toml", TOML.replace("time = 10.0", 'time = "ten"')), 2,
     "regularize.time: expected a number > 0.0, got 'ten'"),
    ("pipeline unknown flow", ("toml", TOML.replace('flow = "heat"', 'flow = "gaussian"')), 2,
     "regularize.flow: expected one of 'heat'"),
    ("pipeline no input", ("toml", TOML.replace('[values]\npath = "{in}/values.npy"\n', "")), 2,
     "expected exactly one input"),
    ("pipeline unknown backend", ("toml", TOML.replace("report = false", 'report = false\nbackend = "mpi"')), 2,
     "run.backend: expected one of 'serial', 'processes', 'dask', got 'mpi'"),
    ("montage unknown", ["map", "{in}/sphere.obj", "--montage", "no_such_montage", "--signals", "{in}/eeg.npy",
                         "--layout", "channels x time", "--sfreq", "100", "--signal-unit", "V", "--out", "{out}/r.h5",
                         "--flow", "heat", "--time", "1", "--quiet"], 2, "no_such_montage"),
    ("signals without channel names", ["map", "{in}/sphere.obj", "--montage", "biosemi64", "--signals",
                                       "{in}/eeg.npy", "--layout", "channels x time", "--sfreq", "100",
                                       "--signal-unit", "V", "--out", "{out}/r.h5", "--flow", "heat", "--time", "1",
                                       "--quiet"], 2, "channel names"),
    ("inspect not HDF5", ["inspect", "{in}/not.h5"], 2, "not an HDF5 file"),
    ("inspect not cortexflow", ["inspect", "{in}/other.h5"], 2, "not a cortexflow file"),
    ("inspect missing", ["inspect", "{in}/nope.h5"], 2, "no such file"),
    ("inspect damaged file", ["inspect", "{in}/truncated.h5"], 2, "truncated.h5: "),
    ("inspect external link", ["inspect", "{in}/linked.h5"], 2, "/maps is an external link"),
    ("time absurd", _smooth(time="1e300"), 2, "needs 1.9e+297 steps"),
    ("steps over the bound", _smooth() + ["--max-steps", "5"], 2, "more than max_steps = 5"),
    ("beta overflows", _smooth(flow="beltrami") + ["--beta", "1e300"], 2, "out of floating-point range"),
    ("epsilon underflows", _smooth(flow="tv") + ["--epsilon", "1e-300"], 2, "epsilon must be at least 1.5e-154"),
    # the explicit steps shrink like epsilon (the semi-implicit ones do not: multigrid solves them)
    ("epsilon tiny, explicit", _smooth(flow="tv") + ["--epsilon", "1e-100", "--scheme", "rkl2"], 2,
     "more than max_steps = 100000"),
    ("fwhm absurd", _smooth(time=None) + ["--fwhm", "1e300"], 2, "fwhm 1e+300 is out of floating-point range"),
    ("spacing too fine", _smooth(spacing="1e-3"), 2, "band nodes and the run would need about"),
    ("memory over the limit", _smooth(spacing="2") + ["--max-memory", "10MB"], 2, "more than the limit of 10 MB"),
    ("mesh in metres read as mm", [a.replace("sphere.obj", "metres.obj").replace("values.npy", "metres.npy")
                                   for a in _smooth(spacing="1e-5")], 2, "if the coordinates are in m, pass unit='m'"),
    ("setting the flow ignores", _smooth() + ["--beta", "2"], 2, "regularize.beta: used only by flow = 'beltrami'"),
    ("workers on the serial backend", _smooth() + ["--workers", "2"], 2, "the serial backend runs every frame"),
    ("scheduler without dask", _smooth() + ["--backend", "processes", "--scheduler", "tcp://127.0.0.1:1"], 2,
     "would ignore it"),
    ("values (V, 3) without a layout", [a.replace("values.npy", "vec.npy") for a in SMOOTH], 2,
     "3 channels of one frame, or 3 frames"),
    ("values (V, V) without a layout", [a.replace("values.npy", "square.npy") for a in SMOOTH], 2,
     "does not say which axis is the vertices'"),
    ("values complex", [a.replace("values.npy", "complex.npy") for a in SMOOTH], 2, "complex numbers"),
    ("pipeline names a scheduler", ("toml", TOML.replace("report = false", 'report = false\nbackend = "dask"\n'
                                                         'scheduler = "tcp://203.0.113.9:8786"')), 2,
     "a pipeline file cannot name a Dask scheduler"),
    ("pipeline output elsewhere", ("toml", TOML.replace('output = "{out}/r.h5"', 'output = "/etc/passwd"')), 2,
     "outside the pipeline file's directory"),
    ("pipeline output up the tree", ("toml", TOML.replace('output = "{out}/r.h5"', 'output = "../r.h5"')), 2,
     "outside the pipeline file's directory"),
]


@pytest.mark.parametrize("name, argv, code, message", CASES, ids=[c[0] for c in CASES])
def test_bad_input(name, argv, code, message, inputs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    before = sorted(p.name for p in inputs.iterdir())
    if isinstance(argv, tuple):
        toml = tmp_path / "pipeline.toml"
        toml.write_text(argv[1].format(**{"in": inputs, "out": out}))
        argv = ["run", str(toml)]
    else:
        argv = [a.replace("{in}", str(inputs)).replace("{out}", str(out)) for a in argv]
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err
    assert list(out.iterdir()) == []  # nothing left behind, not even a partial file or a cache
    assert sorted(p.name for p in inputs.iterdir()) == before


def test_existing_output_is_not_overwritten(inputs, tmp_path, capsys):
    from cortexflow.io import Writer

    target = tmp_path / "r.h5"
    w = Writer(target, key="another-configuration", config={})
    w.mark_ready()
    w.finish()
    before = target.read_bytes()
    argv = [a.replace("{in}", str(inputs)).replace("{out}", str(tmp_path)) for a in SMOOTH]
    assert cli.main(argv) == cli.EXIT_EXISTS
    assert "output exists (made by another configuration)" in capsys.readouterr().err
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]


def test_partial_of_another_configuration_is_not_resumed(inputs, tmp_path, capsys):
    from cortexflow.io import Writer, partial_path

    w = Writer(tmp_path / "r.h5", key="another-configuration", config={})
    w.create_map("regularized", 1, 162, 1)
    w.mark_ready()
    w.close()
    argv = [a.replace("{in}", str(inputs)).replace("{out}", str(tmp_path)) for a in SMOOTH]
    assert cli.main(argv) == cli.EXIT_BAD_INPUT
    assert "different configuration" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == [partial_path(tmp_path / "r.h5").name]
