"""The heat flow's Laplacian at faces cut by tags: consistent on the node's own sheet, blind to the other."""
import numpy as np
import pytest

from cortexflow.core.grid import Band, Grid
from cortexflow.kernels import stencils


def _two_sheets(h, n=3):
    """A full box band whose nodes with x_0 >= h/2 carry the opposite tag (another sheet)."""
    grid = Grid([-1.0] * n, h, [int(round(2 / h)) + 1] * n)
    band = Band(grid, np.arange(np.prod(grid.shape)))
    tags = np.zeros((len(band), n))
    tags[:, 0] = np.where(band.points[:, 0] < h / 2, 1.0, -1.0)
    return band, tags


def _laplacian(band, tags, w):
    h = band.grid.spacing
    out = np.empty_like(w)
    active = band.has_full_stencil(1)
    stencils.laplacian(w, w, band.neighbors, 1.0 / h ** 2, active, tags, 0.0, 0.0, out)
    return out, active


@pytest.mark.parametrize("n", [2, 3])
def test_cut_laplacian_is_exact_for_data_linear_across_the_cut_and_never_reads_the_other_sheet(n):
    band, tags = _two_sheets(0.1, n)
    x = band.points
    other = tags[:, 0] < 0
    # linear across the cut (along x_0), quadratic along it
    f = 1 + x[:, 0] - 2 * x[:, 1] ** 2 + 3 * x[:, 0] * x[:, -1]
    exact = -4.0
    w = np.where(other, 1e6, f)[:, None]  # other-sheet values must not enter
    out, active = _laplacian(band, tags, w)
    # nodes of the first sheet next to the cut (x_0 = 0): their +x_0 neighbour is on the other sheet
    edge = active & ~other & np.isclose(x[:, 0], 0.0) & np.all(np.abs(x[:, 1:]) < 0.8, axis=1)
    assert edge.sum() > 10
    np.testing.assert_allclose(out[edge, 0], exact, atol=1e-8)


def test_cut_laplacian_stays_bounded_at_the_cut():
    # smooth data on the first sheet: next to the cut the Laplacian misses the second derivative
    # across the cut, an error that does not grow as h -> 0, where a closed face (the node's own
    # value standing in for the neighbour) leaves one of order |grad f| / h
    errors, closed = [], []
    for h in (0.1, 0.05, 0.025):
        band, tags = _two_sheets(h)
        x = band.points
        f = np.sin(2 * x[:, 0] + x[:, 1]) * np.cos(3 * x[:, 2])
        lap = -(4 + 1 + 9) * f
        out, active = _laplacian(band, tags, f[:, None])
        edge = active & (tags[:, 0] > 0) & np.isclose(x[:, 0], 0.0) & np.all(np.abs(x[:, 1:]) < 0.5, axis=1)
        errors.append(np.max(np.abs(out[edge, 0] - lap[edge])))
        # the same nodes with the face closed: f_i instead of the ghost 2 f_i - f_lo
        lo = band.neighbors[edge, 0]
        closed.append(np.max(np.abs(out[edge, 0] - (f[edge] - f[lo]) / h ** 2 - lap[edge])))
    assert max(errors) <= 4.0 + 1e-9  # |d^2 f / dx_0^2| <= 4
    assert closed[-1] > 3 * closed[0] and closed[-1] > 10 * errors[-1]
