"""The docs agree with the code: the README's Python runs as written, the numbers the guides quote are the
code's, documented shapes work; messages: --quiet prints nothing but errors, --debug works after the subcommand."""
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cortexflow.app import cli

ROOT = Path(__file__).resolve().parents[1]


def test_readme_python_runs_as_written():
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(encoding="utf-8"), re.S)
    assert blocks
    namespace = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102 - the README's own example
    values = np.ravel(namespace["values"])
    assert values.shape == (2,) and 0.97 < values[0] < 1.0 and 0.78 < values[1] < 0.81


def test_guides_quote_the_code():
    from cortexflow.app.demo import DEMO_CONFIG
    from cortexflow.mesh import default_spacing
    from cortexflow.pipeline.steps import load_mesh

    mesh = load_mesh("fsaverage5:pial_left")
    spacing = default_spacing(mesh.vertices, mesh.faces)
    guide = (ROOT / "docs" / "user-guide.md").read_text(encoding="utf-8")
    assert f"{spacing:.2f} mm for fsaverage5's left pial surface" in guide
    tutorial = (ROOT / "docs" / "tutorial.md").read_text(encoding="utf-8")
    frames = DEMO_CONFIG["synthetic"]["frames"]
    assert f"{frames} frames at 250 Hz" in tutorial and f"each {frames} x 20484 x 1" in tutorial


def test_leave_one_out_with_the_documented_shapes():
    from cortexflow.sensors import leave_one_out, read_montage

    montage = read_montage("fsaverage_1005").pick(read_montage("biosemi64").names)
    z = montage.positions[:, 2] - montage.positions[:, 2].mean()  # a smooth (degree 1) field
    one = leave_one_out(montage, z, "spline")
    many = leave_one_out(montage, np.stack([z, 2 * z], axis=1), "spline")
    assert one.shape == z.shape and many.shape == (len(z), 2)
    np.testing.assert_allclose(many[:, 1], 2 * one, rtol=1e-10, atol=1e-15)
    assert np.abs(one - z).max() < 0.05 * np.abs(z).max()


def test_map_help_says_what_an_eeg_map_is(capsys):
    assert cli.main(["map", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "scalp potential carried onto the cortex" in text and "not a source estimate" in text


def test_debug_after_the_subcommand(tmp_path, capsys):
    missing = str(tmp_path / "none.h5")
    assert cli.main(["inspect", missing, "--debug"]) == cli.EXIT_BAD_INPUT
    assert "Traceback" in capsys.readouterr().err
    assert cli.main(["--debug", "inspect", missing]) == cli.EXIT_BAD_INPUT
    assert "Traceback" in capsys.readouterr().err
    assert cli.main(["inspect", missing]) == cli.EXIT_BAD_INPUT
    assert "Traceback" not in capsys.readouterr().err


@pytest.fixture(scope="module")
def unit_field_inputs(tmp_path_factory):
    """A sphere and 3-vectors of length 2: the unit constraint warns that the input violates it."""
    from cortexflow.mesh import write_mesh
    from data_synth.surfaces import icosphere

    d = tmp_path_factory.mktemp("quiet")
    v, f = icosphere(2, radius=50.0)
    write_mesh(d / "s.obj", v, f)
    np.save(d / "vectors.npy", 2.0 * v / np.linalg.norm(v, axis=1, keepdims=True))
    return d


def _cortexflow(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "cortexflow", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=600)


def test_quiet_prints_nothing_but_errors(unit_field_inputs):
    d = unit_field_inputs
    argv = ["smooth", "s.obj", "--values", "vectors.npy", "--flow", "heat", "--time", "1", "--spacing", "5",
            "--constraint", "unit", "--no-report", "--values-layout", "vertices x channels"]
    loud = _cortexflow(*argv, "--out", "loud.h5", cwd=d)
    assert loud.returncode == 0, loud.stderr
    assert "cortexflow: warning:" in loud.stderr and "UserWarning" not in loud.stderr  # one line, no source line
    quiet = _cortexflow(*argv, "--out", "quiet.h5", "--quiet", cwd=d)
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == "", quiet.stderr
    argv[argv.index("--time") + 1] = "2"  # another configuration for the same output: refused, said on stderr
    error = _cortexflow(*argv, "--out", "quiet.h5", "--quiet", cwd=d)
    assert error.returncode == cli.EXIT_EXISTS and error.stderr.startswith("cortexflow: error:")
