"""The interactive viewer: a self-contained page that a real headless browser (Chromium) renders with WebGL."""
import shutil
import subprocess

import numpy as np
import pytest

from cortexflow.app import cli
from cortexflow.viz.viewer import viewer_figure, write_viewer

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# the flags that work on machines without a display or network (no sandbox as root, software WebGL)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader", "--window-size=1200,950", "--virtual-time-budget=20000"]


def _chromium(tmp_path, *args):
    profile = tmp_path / "profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args], capture_output=True, text=True,
                          timeout=180)


def test_figure_has_both_hemispheres_frames_electrodes_and_units(two_hemisphere_file):
    path, *_ = two_hemisphere_file
    fig = viewer_figure(path, "regularized")
    meshes = [t for t in fig.data if t.type == "mesh3d"]
    assert [t.name for t in meshes] == ["left", "right"] and len(meshes[0].x) == 10242
    assert any(t.type == "scatter3d" and list(t.text) == ["Cz", "Oz"] for t in fig.data)
    assert len(fig.frames) == 6 and len(fig.layout.sliders[0].steps) == 6
    assert fig.layout.coloraxis.colorbar.title.text == "µV"  # the map is stored in V, about 1 µV
    assert fig.layout.sliders[0].steps[2].label == "t = 0.108 s"
    assert np.max(np.abs(fig.frames[0].data[0].intensity)) > 0.5  # values shown in µV
    with pytest.raises(KeyError, match="no map named"):
        viewer_figure(path, "nope")


def test_the_page_says_what_the_map_is(tmp_path):
    from cortexflow.io import Writer
    from data_synth.surfaces import icosphere

    v, f = icosphere(2, radius=50.0)
    with Writer(tmp_path / "d.h5", key="k", config={}) as w:
        w.write_surface(v, f)
        w.create_map("interpolated", 1, len(v), 1, unit="V", attrs={"description": "a scalp potential, not <a> source"})
        w.write_frames("interpolated", 0, 1e-6 * v[None, :, :1])
        w.mark_ready()
        w.finish()
    text = write_viewer(tmp_path / "d.h5").read_text()
    assert "a scalp potential, not &lt;a&gt; source" in text


def test_view_command_writes_a_self_contained_page(two_hemisphere_file, tmp_path, capsys):
    path, *_ = two_hemisphere_file
    out = tmp_path / "view.html"
    assert cli.main(["view", str(path), "--out", str(out), "--frames", "0:6:2"]) == 0
    assert str(out) in capsys.readouterr().out
    text = out.read_text()
    assert "<script src=" not in text  # plotly's JavaScript is inside: no network needed
    assert 'Plotly.newPlot' in text and "t = 0.116 s" in text


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium installed (apt-get install chromium; .ci/run does): "
                                             "the page is not rendered in a real browser")
def test_chromium_renders_the_surface(two_hemisphere_file, tmp_path):
    """Headless Chromium loads the page, WebGL draws the two hemispheres: the page has its canvases and the
    scene's part of a screenshot has many colours (a blank or failed canvas has one)."""
    import matplotlib.image

    path, *_ = two_hemisphere_file
    page = write_viewer(path, out=tmp_path / "view.html")
    dom = _chromium(tmp_path, "--dump-dom", page.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert dom.stdout.count("<canvas") >= 1 and "gl-container" in dom.stdout
    shot = tmp_path / "shot.png"
    run = _chromium(tmp_path, f"--screenshot={shot}", page.as_uri())
    assert run.returncode == 0 and shot.exists(), run.stderr[-2000:]
    pixels = matplotlib.image.imread(shot)[..., :3]
    h, w = pixels.shape[:2]
    scene = pixels[int(0.12 * h):int(0.55 * h), int(0.25 * w):int(0.75 * w)]  # left of the colour bar
    colours = np.unique((scene * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 500, len(colours)
    blue = (scene[..., 2] > scene[..., 0] + 0.2).mean()  # both signs of the map appear
    red = (scene[..., 0] > scene[..., 2] + 0.2).mean()
    assert blue > 0.02 and red > 0.02, (blue, red)
