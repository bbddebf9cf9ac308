"""Masks: the flows run inside a region of the surface, nothing crosses its border, the outside keeps its values;
masks read from FreeSurfer labels and annotations, GIFTI label files and arrays; fsaverage5's cortex."""
import numpy as np
import pytest

from cortexflow.app import cli
from cortexflow.flows import Beltrami, Heat
from cortexflow.io import read
from cortexflow.mesh import Mesh, MeshError, read_mask, regularize_vertices, surface_level_set, write_mesh
from cortexflow.pipeline.steps import load_mask, load_mesh
from data_synth.surfaces import icosphere


def _hemisphere_case(level, h):
    v, f = icosphere(level, radius=1.0)
    ls = surface_level_set(Mesh(v, f, "m", "sphere"), h)
    return v, f, ls, v[:, 2] >= -1e-9


def test_heat_inside_a_mask_is_the_neumann_problem():
    """On the upper hemisphere with a cut border, P2(z) (zero normal derivative at the equator) decays as
    exp(-6 t), whatever lies outside; the error falls with the grid (first order: the border is placed
    between vertex rows)."""
    errors = []
    for level, h in ((3, 0.1), (4, 0.05)):
        v, f, ls, mask = _hemisphere_case(level, h)
        p2 = (3 * v[:, 2] ** 2 - 1) / 2
        u = np.where(mask, p2, 10.0)
        t = 0.05
        out, _ = regularize_vertices(ls.with_mask(mask), u[None, :, None], Heat(), t)
        exact = np.exp(-6 * t) * p2
        errors.append(np.abs(out[0, mask, 0] - exact[mask]).max() / np.abs(exact).max())
        assert np.array_equal(out[0, ~mask, 0], u[~mask])  # the outside keeps its values
    assert errors[1] < 0.025, errors
    assert np.log2(errors[0] / errors[1]) > 0.7, errors


def test_heat_drops_axes_at_contacts_of_two_sheets_not_at_a_mask_border():
    """The heat Laplacian's links: at a mask border (labels differ) the face stays closed, the Neumann
    condition above; between the two banks of a narrow fold (tags differ) the axis drops out."""
    from cortexflow.flows.contacts import band_links, contact_links
    from cortexflow.mesh import mesh_level_set
    from data_synth.surfaces import folded_sphere

    v, f, ls, mask = _hemisphere_case(3, 0.1)
    plain, masked = ls.levelsets[0].manifold, ls.with_mask(mask).levelsets[0].manifold
    assert np.sum(band_links(masked) != band_links(plain)) > 100  # the border cuts faces
    assert np.array_equal(contact_links(masked), band_links(masked))  # and heat keeps them closed
    fs = folded_sphere(gap=0.06, depth=0.4, spacing=0.02)
    folded = mesh_level_set(fs.vertices, fs.faces, spacing=0.05, unit="m")
    links, heat = band_links(folded.manifold), contact_links(folded.manifold)
    changed = np.flatnonzero(links != heat)
    assert np.all((heat & ~links) == 0)  # bits are only cleared
    assert len(changed) > 0.8 * len(folded.folds.contact_nodes) and np.isin(changed, folded.folds.contact_nodes).all()
    # a node that meets the other bank along every axis keeps two axes, the two closest to its normal
    # (with none left it would follow only the penalty's pull toward its extrapolating extension, with one
    # the pull still wins on fsaverage5's right pial: growing modes)
    every = (1 << folded.manifold.neighbors.shape[1]) - 1
    kept = ((heat & every) == 0) & ((links & every) != 0)
    assert not kept.any()
    # those nodes: every axis with a neighbour has one on the other bank; the kept axes are the two of them
    # with a neighbour on the node's bank that lie closest to its normal, with their links as they were
    nbr = folded.manifold.neighbors
    n_axes = nbr.shape[1] // 2
    bits = (links[:, None] >> np.arange(2 * n_axes)) & 1  # (N, 2n)
    across = ((nbr >= 0) & (bits == 0)).reshape(-1, n_axes, 2).any(axis=2)  # (N, n)
    present = (nbr >= 0).reshape(-1, n_axes, 2).any(axis=2)
    lone = np.flatnonzero(np.all(across | ~present, axis=1) & present.any(axis=1) & ((links & every) != 0))
    assert len(lone) > 10
    axes = (links[:, None] >> (2 * np.arange(n_axes))) & 3  # (N, n) neighbour bits per axis
    share = np.linalg.norm(folded.manifold.normals, axis=2)  # (N, n): each axis's part of the normal
    ranked = np.argsort(-np.where(axes[lone] != 0, share[lone], -1.0), axis=1, kind="stable")[:, :2]
    expected = np.zeros(len(lone), dtype=np.int64)
    for q in range(2):
        d = ranked[:, q]
        expected |= axes[lone, d].astype(np.int64) << (2 * d)
    assert np.all((heat[lone] & every) == expected)
    two = np.count_nonzero((axes[lone] != 0), axis=1) >= 2
    assert two.sum() > 10  # most such nodes keep two axes, not one


@pytest.mark.parametrize("flow, t", [(Heat(), 0.02), (Beltrami(beta=2.0), 0.005)], ids=["heat", "beltrami"])
def test_nothing_crosses_the_border(flow, t):
    """The result inside does not depend, to the last bit, on the values outside; a constant inside stays
    constant next to a very different outside."""
    v, f, ls, mask = _hemisphere_case(3, 0.1)
    masked = ls.with_mask(mask)
    inside = np.cos(3 * v[:, 0]) + v[:, 1]
    a, _ = regularize_vertices(masked, np.where(mask, inside, -4.0)[None, :, None], flow, t)
    b, _ = regularize_vertices(masked, np.where(mask, inside, 7.0 * v[:, 0])[None, :, None], flow, t)
    assert np.array_equal(a[0, mask], b[0, mask])
    c, _ = regularize_vertices(masked, np.where(mask, 2.0, -3.0)[None, :, None], flow, t)
    assert np.abs(c[0, mask, 0] - 2.0).max() < 1e-8
    unmasked, _ = regularize_vertices(ls, np.where(mask, 2.0, -3.0)[None, :, None], flow, t)
    assert np.abs(unmasked[0, mask, 0] - 2.0).max() > 0.1  # without the mask the outside leaks in


def test_smooth_vertex_values_takes_a_mask():
    from cortexflow.mesh import smooth_vertex_values

    v, f, _, mask = _hemisphere_case(3, 0.1)
    u = np.where(mask, 1.0, 5.0)
    out, _ = smooth_vertex_values(v, f, u, "heat", time=0.02, spacing=0.1, unit="m", mask=mask)
    assert np.abs(out[0, mask, 0] - 1.0).max() < 1e-8 and np.array_equal(out[0, ~mask, 0], u[~mask])


def test_a_part_outside_the_mask_keeps_its_values():
    v, f = icosphere(3, radius=1.0)
    mesh = Mesh(np.vstack([v, v + [3.0, 0, 0]]), np.vstack([f, f + len(v)]), "m", "two", ("left", "right"),
                np.repeat([0, 1], len(v)))
    ls = surface_level_set(mesh, 0.1)
    mask = np.zeros(2 * len(v), dtype=bool)
    mask[: len(v)] = True
    u = np.concatenate([v[:, 0], v[:, 0]])
    out, _ = regularize_vertices(ls.with_mask(mask), u[None, :, None], Heat(), 0.05)
    assert np.array_equal(out[0, len(v):, 0], u[len(v):])
    assert np.abs(out[0, :len(v), 0] - np.exp(-0.1) * v[:, 0]).max() < 0.02  # degree 1: exp(-2 t)


def _write_label(path, vertices, coords):
    lines = ["#!ascii label, from test", str(len(vertices))]
    lines += [f"{i} {x:.3f} {y:.3f} {z:.3f} 0.0" for i, (x, y, z) in zip(vertices, coords[vertices])]
    path.write_text("\n".join(lines) + "\n")


def test_mask_readers(tmp_path):
    import nibabel as nib

    v, f = icosphere(2, radius=50.0)
    V = len(v)
    truth = v[:, 2] > 0
    _write_label(tmp_path / "lh.top.label", np.flatnonzero(truth), v)
    assert np.array_equal(read_mask(tmp_path / "lh.top.label", V), truth)
    # an annotation: regions by name, or every labelled region but "unknown"
    labels = np.where(truth, 1, np.where(v[:, 0] > 0, 2, 0)).astype(np.int32)
    ctab = np.array([[25, 5, 25, 0, 0], [220, 20, 10, 0, 0], [20, 220, 60, 0, 0]], dtype=np.int32)
    nib.freesurfer.write_annot(str(tmp_path / "lh.test.annot"), labels, ctab, [b"unknown", b"top", b"side"],
                               fill_ctab=True)
    assert np.array_equal(read_mask(f"{tmp_path / 'lh.test.annot'}:top", V), truth)
    assert np.array_equal(read_mask(tmp_path / "lh.test.annot", V), labels > 0)
    with pytest.raises(MeshError, match="no region named"):
        read_mask(f"{tmp_path / 'lh.test.annot'}:precentral", V)
    # a GIFTI label file
    table = nib.gifti.GiftiLabelTable()
    for key, name in ((0, "???"), (1, "top"), (2, "side")):
        lab = nib.gifti.GiftiLabel(key)
        lab.label = name
        table.labels.append(lab)
    img = nib.gifti.GiftiImage(labeltable=table, darrays=[nib.gifti.GiftiDataArray(labels, intent="NIFTI_INTENT_LABEL",
                                                                                     datatype="NIFTI_TYPE_INT32")])
    nib.save(img, tmp_path / "lh.test.label.gii")
    assert np.array_equal(read_mask(tmp_path / "lh.test.label.gii", V), labels > 0)
    assert np.array_equal(read_mask(f"{tmp_path / 'lh.test.label.gii'}:side", V), labels == 2)
    # per-vertex arrays: npy, mgh
    np.save(tmp_path / "m.npy", truth)
    assert np.array_equal(read_mask(tmp_path / "m.npy", V), truth)
    nib.save(nib.MGHImage(truth.astype(np.float32)[:, None, None], np.eye(4)), tmp_path / "m.mgz")
    assert np.array_equal(read_mask(tmp_path / "m.mgz", V), truth)
    # bad masks
    with pytest.raises(MeshError, match="do not fit a surface"):
        read_mask(tmp_path / "lh.top.label", 10)
    with pytest.raises(MeshError, match="selects no vertex"):
        read_mask(np.zeros(V), V)
    with pytest.raises(MeshError, match="no such mask file"):
        read_mask(tmp_path / "nope.label", V)


def test_mgh_per_vertex_values(tmp_path):
    import nibabel as nib

    from cortexflow.mesh import read_vertex_values

    series = np.arange(12, dtype=np.float32).reshape(4, 3)  # (V, T)
    nib.save(nib.MGHImage(series[:, None, None, :], np.eye(4)), tmp_path / "lh.x.mgz")
    np.testing.assert_array_equal(read_vertex_values(tmp_path / "lh.x.mgz", 4), series.T)
    nib.save(nib.MGHImage(series[:, :1, None], np.eye(4)), tmp_path / "lh.y.mgh")
    np.testing.assert_array_equal(read_vertex_values(tmp_path / "lh.y.mgh", 4), series[:, 0])


def test_one_mask_file_per_hemisphere(tmp_path):
    mesh = load_mesh("fsaverage5:white")
    with pytest.raises(ValueError, match="one per part"):
        load_mask([str(tmp_path / "a.npy")], mesh)
    np.save(tmp_path / "lh.npy", np.arange(10242) % 2)
    np.save(tmp_path / "rh.npy", np.ones(10242))
    mask = load_mask([str(tmp_path / "lh.npy"), str(tmp_path / "rh.npy")], mesh)
    assert mask[:10242].sum() == 5121 and mask[10242:].all()
    cortex = load_mask("fsaverage5:cortex", mesh)
    assert (~cortex[:10242]).sum() == 602 and (~cortex[10242:]).sum() == 588


def test_thickness_in_fsaverage5_cortex_stays_in_the_cortex_range(tmp_path, capsys):
    """`smooth --mask fsaverage5:cortex_left`: the medial wall (thickness near 0) no longer pulls the cortex next
    to it below the cortex's own minimum, and keeps its values."""
    out = tmp_path / "t.h5"
    argv = ["smooth", "fsaverage5:pial_left", "--values", "fsaverage5:thickness_left", "--values-unit", "mm",
            "--out", str(out), "--flow", "heat", "--fwhm", "6", "--spacing", "2", "--no-report", "--quiet"]
    assert cli.main(argv + ["--mask", "fsaverage5:cortex_left"]) == 0, capsys.readouterr().err
    res = read(out)
    x, y = res.maps["input"].data[0, :, 0], res.maps["regularized"].data[0, :, 0]
    cortex = load_mask("fsaverage5:cortex_left", load_mesh("fsaverage5:pial_left"))
    assert np.array_equal(y[~cortex], x[~cortex])
    assert x[cortex].min() <= y[cortex].min() and y[cortex].max() <= x[cortex].max()
    assert res.config["mask"]["path"] == "fsaverage5:cortex_left"
    assert res.maps["regularized"].parameters["mask"] == "fsaverage5:cortex_left"
    assert cli.main(argv + ["--overwrite"]) == 0
    unmasked = read(out).maps["regularized"].data[0, :, 0]
    assert unmasked[cortex].min() < x[cortex].min()  # without the mask: pulled below the cortex's range


def test_mask_on_a_mesh_file_through_a_pipeline(tmp_path, capsys):
    v, f = icosphere(3, radius=50.0)
    write_mesh(tmp_path / "s.obj", v, f)
    np.save(tmp_path / "y.npy", v[:, 0])
    np.save(tmp_path / "mask.npy", v[:, 2] > 0)
    (tmp_path / "p.toml").write_text("""
[run]
output = "out.h5"
report = false
[mesh]
path = "s.obj"
[levelset]
spacing = 5.0
[values]
path = "y.npy"
[mask]
path = "mask.npy"
[regularize]
flow = "heat"
time = 50.0
""")
    assert cli.main(["run", str(tmp_path / "p.toml"), "--quiet"]) == 0, capsys.readouterr().err
    res = read(tmp_path / "out.h5")
    y = res.maps["regularized"].data[0, :, 0]
    assert np.array_equal(y[v[:, 2] <= 0], v[v[:, 2] <= 0, 0]) and not np.allclose(y[v[:, 2] > 0], v[v[:, 2] > 0, 0])
    assert res.inputs["mask"]["name"] == "mask.npy"
