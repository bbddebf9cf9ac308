"""Figures and the report: units (µV for EEG in V, mm² for flow time), each hemisphere's own lateral and
medial views, electrodes, a time course, the per-sensor coregistration table, the interactive view."""
import numpy as np

from cortexflow.viz import figures
from cortexflow.viz.report import result_figures, write_report


def test_display_scale_and_energy_units():
    assert figures.display_scale("V", [3e-6, -8e-6]) == (1e6, "µV")
    assert figures.display_scale("V", [0.5e-6]) == (1e6, "µV")
    assert figures.display_scale("V", [2e-3]) == (1e3, "mV")
    assert figures.display_scale("mm", [2.5]) == (1.0, "mm")
    assert figures.energy_unit("heat", 2.0, "V", "mm") == "V²"
    assert figures.energy_unit("beltrami", 2.0, "mm", "mm") == "mm²"
    assert figures.energy_unit("tv", 1.0, "V", "mm") == "V mm"
    assert figures.energy_unit("pharmonic", 1.5, "V", "mm") == "V^1.5 mm^0.5"


def test_two_hemispheres_each_with_its_own_medial_view_and_electrodes(two_hemisphere_file):
    path, vertices, faces, part_of, _, data = two_hemisphere_file
    sensors = np.array([[-70.0, -20.0, 10.0], [70.0, -20.0, 10.0]])  # beside each hemisphere, in mm
    fig = figures.surface_maps_figure(vertices, faces, {"map": data[0] * 1e6}, unit="µV", part_of=part_of,
                                      part_names=["left", "right"], sensors=sensors)
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in axes] == ["map — left lateral", "map — left medial", "map — right lateral",
                                               "map — right medial"]
    # each panel draws one hemisphere only: the left's medial panel has the left's faces, not the right's
    assert len(axes[1].collections[0].get_facecolors()) == int(np.all(part_of[faces] == 0, axis=1).sum())
    # the electrode beside the left hemisphere faces the left lateral camera, not the left medial one
    dots = [len(ax.collections[1].get_offsets()) if len(ax.collections) > 1 else 0 for ax in axes]
    assert dots[0] >= 1 and dots[2] >= 1
    assert fig.axes[-1].get_ylabel() == "µV"


def test_report_has_units_time_course_sensor_table_and_viewer(two_hemisphere_file, tmp_path):
    path, *_ = two_hemisphere_file
    figs = result_figures(path)
    assert set(figs) == {"maps", "time_course"}
    assert figs["time_course"].axes[0].get_ylabel() == "RMS (µV)"
    assert figs["time_course"].axes[0].get_xlabel() == "time (s)"
    html = write_report(path, tmp_path / "r.html").read_text()
    assert "Time course" in html and "Interactive view" in html and "Plotly.newPlot" in html
    assert write_report(path, tmp_path / "s.html", viewer=False).stat().st_size < 2_000_000


def test_energy_figure_labels():
    fig = figures.energy_figure(np.linspace(0, 4, 5)[None], np.linspace(2, 1, 5)[None], unit="mm²",
                                energy_unit="V²")
    assert fig.axes[0].get_xlabel() == "flow time (mm²)" and fig.axes[0].get_ylabel() == "energy (V²)"


def test_one_frame_has_no_time_course(tmp_path):
    from cortexflow.io import Writer
    from data_synth.surfaces import icosphere

    v, f = icosphere(2, radius=50.0)
    with Writer(tmp_path / "one.h5", key="k", config={}) as w:
        w.write_surface(v, f)
        w.create_map("input", 1, len(v), 1, unit="mm")
        w.write_frames("input", 0, v[None, :, :1])
        w.mark_ready()
        w.finish()
    assert set(result_figures(tmp_path / "one.h5")) == {"maps"}


def test_eeg_energy_in_microvolts(tmp_path):
    from cortexflow.io import Writer
    from data_synth.surfaces import icosphere

    v, f = icosphere(2, radius=50.0)
    with Writer(tmp_path / "e.h5", key="k", config={}) as w:
        w.write_surface(v, f)
        w.create_map("regularized", 2, len(v), 1, unit="V", parameters={"flow": "beltrami"}, diagnostics=True,
                     energy_samples=3)
        for i in range(2):
            w.write_frame("regularized", i, 1e-6 * v[:, :1], {"energy_initial": 4e-12, "energy_final": 1e-12,
                                                               "seconds": 1.0, "steps": 3, "residual": np.nan,
                                                               "energy": np.array([4e-12, 2e-12, 1e-12]),
                                                               "energy_time": np.array([0.0, 1.0, 2.0])})
        w.mark_ready()
        w.finish()
    ax = result_figures(tmp_path / "e.h5")["energy_regularized"].axes[0]
    assert ax.get_ylabel() == "energy (µV²)" and ax.get_xlabel() == "flow time (mm²)"
    assert np.allclose(ax.lines[0].get_ydata(), [4.0, 2.0, 1.0])
