"""Synthetic EEG with ground truth: current dipoles on a cortex, potentials on a sphere head.

Forward models (positions in metres, moments in A·m, potentials in volts):

``'homogeneous'`` (default)
    Insulated homogeneous sphere of radius R and conductivity sigma, centre c.  For a
    dipole q at r0 and an electrode r on the sphere (both relative to c), with
    d = r - r0 (Frank 1952; Brody, Terry & Ideker 1973; Mosher, Leahy & Lewis 1999,
    homogeneous-sphere formula):

    .. math:: V(r) = \\frac{1}{4\\pi\\sigma}\\, q \\cdot \\left[ \\frac{2 d}{|d|^3}
              + \\frac{|d|\\, r + R\\, d}{R\\, F} \\right], \\qquad
              F = |d| \\left(R |d| + R^2 - r_0 \\cdot r\\right).

    It is the gradient in r0 of the Neumann function of the sphere on its boundary,
    ``(1/4 pi sigma) sum_n (2n+1)/n r0^n / R^(n+1) P_n(cos gamma)``, which the tests
    check term by term.

``'mne-sphere'``
    MNE-Python's multi-shell sphere (``mne.make_sphere_model`` with its default four
    shells: relative radii 0.90, 0.92, 0.97, 1.0 and conductivities 0.33, 1.0, 0.004,
    0.33 S/m; Berg-Scherg approximation), evaluated by ``mne.make_forward_solution``.

Electrodes are projected radially onto the head sphere (fitted to the montage) before
the formula is applied; the ground truth at any other point (e.g. the vertices of a
target surface) is the potential at its radial projection onto that sphere.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sensors import Montage, Signals, fit_sphere, read_montage
from ..utils import Registry, length_factor

__all__ = ["HEAD_MODELS", "SphereHead", "SyntheticEEG", "fsaverage_montage", "fsaverage5_cortex", "sphere_leadfield",
           "simulate_eeg"]

SIGMA_BRAIN = 0.33  # S/m


def fsaverage_montage(names="biosemi64"):
    """Electrodes of a real montage placed on MNE's fsaverage head (metres, fsaverage MRI frame).

    Parameters
    ----------
    names : str | sequence of str
        The channel names, or the name of an MNE built-in montage whose names to use
        (default: the 64 channels of ``biosemi64``, all present in ``fsaverage_1005``).

    Returns
    -------
    montage : Montage
        Same frame as nilearn's fsaverage5 surfaces (which are in millimetres).
    """
    if isinstance(names, str):
        names = read_montage(names).names
    picked = read_montage("fsaverage_1005").pick(names)
    return Montage(picked.names, picked.positions, f"fsaverage_1005[{len(picked)}]")


def fsaverage5_cortex(surface="pial"):
    """Both hemispheres of nilearn's fsaverage5 as one mesh (millimetres).

    Parameters
    ----------
    surface : {'pial', 'white_matter', 'inflated', 'sphere'}
        Which of nilearn's fsaverage5 meshes.

    Returns
    -------
    vertices : ndarray, shape (20484, 3)
    faces : ndarray of int64, shape (40960, 3)
    """
    from nilearn import datasets

    mesh = datasets.load_fsaverage()[surface]
    left, right = mesh.parts["left"], mesh.parts["right"]
    vertices = np.vstack([left.coordinates, right.coordinates]).astype(np.float64)
    faces = np.vstack([left.faces, right.faces + len(left.coordinates)]).astype(np.int64)
    return vertices, faces


@dataclass(frozen=True)
class SphereHead:
    """Sphere head model.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre (m).
    radius : float
        Scalp radius (m).
    sigma : float
        Conductivity of the homogeneous model (S/m).
    model : {'homogeneous', 'mne-sphere'}
    shells : tuple (relative_radii, sigmas), optional
        Shells of the 'mne-sphere' model, innermost first (default: MNE's four shells).
    """

    center: np.ndarray
    radius: float
    sigma: float = SIGMA_BRAIN
    model: str = "homogeneous"
    shells: tuple = None

    def project(self, points):
        """Radial projections of points onto the sphere."""
        p = np.asarray(points, dtype=np.float64) - self.center
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        if np.any(norm == 0):
            raise ValueError("a point coincides with the sphere centre; its radial projection is undefined")
        return self.center + self.radius * p / norm


def _homogeneous(electrodes, dipoles, head):
    R = head.radius
    r = electrodes - head.center                      # (P, 3), on the sphere
    r0 = dipoles - head.center                        # (D, 3)
    d = r[:, None, :] - r0[None, :, :]                # (P, D, 3)
    dn = np.linalg.norm(d, axis=2, keepdims=True)
    F = dn * (R * dn + R**2 - np.einsum("dk,pk->pd", r0, r)[..., None])
    field = 2 * d / dn**3 + (dn * r[:, None, :] + R * d) / (R * F)
    return field / (4 * np.pi * head.sigma)           # (P, D, 3)


def _mne_sphere(electrodes, dipoles, head):
    import mne

    names = [f"E{i}" for i in range(len(electrodes))]
    info = mne.create_info(names, 1000.0, "eeg")
    info.set_montage(mne.channels.make_dig_montage(dict(zip(names, electrodes)), coord_frame="head"),
                     verbose="error")
    kwargs = {} if head.shells is None else dict(relative_radii=head.shells[0], sigmas=head.shells[1])
    sphere = mne.make_sphere_model(r0=tuple(head.center), head_radius=head.radius, verbose="error", **kwargs)
    inner = sphere["layers"][0]["rad"]
    deep = np.linalg.norm(dipoles - head.center, axis=1) >= inner
    if deep.any():
        raise ValueError(f"{int(deep.sum())} dipoles lie outside the innermost shell (radius {inner:.4f} m)")
    src = mne.setup_volume_source_space(pos=dict(rr=dipoles, nn=np.tile([0.0, 0.0, 1.0], (len(dipoles), 1))),
                                        sphere_units="m", mindist=0.0, exclude=0.0, verbose="error")
    if src[0]["nuse"] != len(dipoles):
        raise ValueError(f"MNE kept {src[0]['nuse']} of {len(dipoles)} dipoles")
    fwd = mne.make_forward_solution(info, None, src, sphere, meg=False, eeg=True, verbose="error")
    gain = fwd["sol"]["data"]                         # (P, 3 D), free orientation, head frame
    return gain.reshape(len(electrodes), len(dipoles), 3)


#: forward models of a sphere head
HEAD_MODELS = Registry("model", [
    ("homogeneous", _homogeneous, "a homogeneous sphere (closed form)"),
    ("mne-sphere", _mne_sphere, "MNE's four-shell sphere (brain, CSF, skull, scalp: the skull smooths the potentials)"),
])


def sphere_leadfield(points, dipoles, head):
    """Potential per unit dipole moment at the radial projections of ``points``.

    Parameters
    ----------
    points : array_like, shape (P, 3)
        Where to evaluate (m); each is projected radially onto the head sphere.
    dipoles : array_like, shape (D, 3)
        Dipole positions (m), inside the sphere.
    head : SphereHead

    Returns
    -------
    leadfield : ndarray, shape (P, D, 3)
        Volts per A·m for each moment component.
    """
    dipoles = np.atleast_2d(np.asarray(dipoles, dtype=np.float64))
    depth = np.linalg.norm(dipoles - head.center, axis=1)
    if np.any(depth >= head.radius):
        raise ValueError(f"{int((depth >= head.radius).sum())} dipoles lie outside the head sphere")
    electrodes = head.project(points)
    if head.model not in HEAD_MODELS:
        raise ValueError(f"model must be 'homogeneous' or 'mne-sphere', got {head.model!r}")
    return HEAD_MODELS.get(head.model).target(electrodes, dipoles, head)


@dataclass(frozen=True)
class SyntheticEEG:
    """Synthetic recording and its ground truth.

    Attributes
    ----------
    signals : Signals
        Noisy potentials at the sensors, volts, channels x time.
    clean : ndarray, shape (C, T)
        Noise-free potentials at the sensors (V).
    montage : Montage
        The sensors (m).
    head : SphereHead
    dipole_vertices : ndarray of int, shape (D,)
        Cortex vertices carrying the dipoles.
    dipole_positions, dipole_moments : ndarray, shape (D, 3)
        Positions (m) and moments (A·m, at unit time course).
    time_courses : ndarray, shape (D, T)
        Dimensionless amplitudes multiplying the moments.
    """

    signals: Signals
    clean: np.ndarray
    montage: Montage
    head: SphereHead
    dipole_vertices: np.ndarray
    dipole_positions: np.ndarray
    dipole_moments: np.ndarray
    time_courses: np.ndarray

    def potential_factors(self, points, unit="m"):
        """Ground-truth potentials at the radial projections of ``points`` as factors:
        ``spatial`` (P, D), the potential of each dipole at unit amplitude (V), and
        ``temporal`` (D, T), the amplitudes. ``unit`` ('m', 'cm', 'mm') is that of ``points``."""
        scale = length_factor(unit, "unit")
        lead = sphere_leadfield(np.asarray(points, dtype=np.float64) * scale, self.dipole_positions, self.head)
        return np.einsum("pdk,dk->pd", lead, self.dipole_moments), self.time_courses

    def potentials_at(self, points, unit="m"):
        """Ground-truth potentials (V), shape (P, T), at the radial projections of ``points``."""
        spatial, temporal = self.potential_factors(points, unit)
        return spatial @ temporal


def _time_courses(n_dipoles, times, rng):
    """Gaussian-windowed sinusoids, 4-30 Hz, peaks spread over the recording."""
    freq = rng.uniform(4.0, 30.0, n_dipoles)
    span = times[-1] - times[0] if len(times) > 1 else 1.0
    peak = times[0] + span * (np.arange(n_dipoles) + 0.5) / n_dipoles
    width = span / (2.0 * n_dipoles) + 1e-12
    phase = rng.uniform(0, 2 * np.pi, n_dipoles)
    return np.exp(-0.5 * ((times - peak[:, None]) / width) ** 2) * np.sin(
        2 * np.pi * freq[:, None] * times + phase[:, None])


def simulate_eeg(montage=None, *, n_dipoles=3, moment=20e-9, sfreq=250.0, n_times=250, noise=0.5e-6,
                 model="homogeneous", sigma=SIGMA_BRAIN, min_depth=0.01, dipole_vertices=None,
                 time_courses=None, seed=0):
    """Dipoles normal to fsaverage5's pial surface, potentials at a montage, sensor noise.

    Parameters
    ----------
    montage : Montage, optional
        Sensors in fsaverage's frame, metres (default :func:`fsaverage_montage`).
    n_dipoles : int
        Number of dipoles, at random pial vertices at least ``min_depth`` (m) inside the
        head sphere.
    moment : float
        Dipole moment (A·m); 20 nA·m is a typical evoked source.
    sfreq : float
        Sampling frequency (Hz).
    n_times : int
        Number of samples.
    noise : float
        Standard deviation (V) of white Gaussian sensor noise.
    model : {'homogeneous', 'mne-sphere'}
        Forward model (see the module docstring).
    sigma : float
        Conductivity of the homogeneous sphere (S/m).
    min_depth : float
        Minimal distance of a random dipole below the head sphere (m).
    dipole_vertices : array_like of int, optional
        Choose the pial vertices instead of drawing them.
    time_courses : array_like, shape (D, n_times), optional
        Amplitudes multiplying the moments (default: Gaussian-windowed sinusoids).
    seed : int
        Random seed.

    Returns
    -------
    eeg : SyntheticEEG
    """
    import igl

    rng = np.random.default_rng(seed)
    montage = fsaverage_montage() if montage is None else montage
    center, radius, _ = fit_sphere(montage.positions)
    head = SphereHead(center, radius, sigma, model)
    vertices, faces = fsaverage5_cortex("pial")
    vertices = vertices * 1e-3
    normals = igl.per_vertex_normals(vertices, faces)
    if dipole_vertices is None:
        limit = radius - min_depth if model == "homogeneous" else 0.9 * radius - min_depth
        eligible = np.flatnonzero(np.linalg.norm(vertices - center, axis=1) < limit)
        dipole_vertices = rng.choice(eligible, size=n_dipoles, replace=False)
    dipole_vertices = np.asarray(dipole_vertices, dtype=np.int64)
    positions = vertices[dipole_vertices]
    moments = moment * normals[dipole_vertices]
    times = np.arange(n_times) / sfreq
    if time_courses is None:
        time_courses = _time_courses(len(dipole_vertices), times, rng)
    time_courses = np.asarray(time_courses, dtype=np.float64)
    if time_courses.shape != (len(dipole_vertices), n_times):
        raise ValueError(f"time_courses must have shape {(len(dipole_vertices), n_times)}, got {time_courses.shape}")
    lead = sphere_leadfield(montage.positions, positions, head)
    clean = np.einsum("pdk,dk,dt->pt", lead, moments, time_courses)
    noisy = clean + noise * rng.standard_normal(clean.shape)
    signals = Signals(noisy, sfreq, montage.names, 0.0, (), "simulate_eeg")
    return SyntheticEEG(signals, clean, montage, head, dipole_vertices, positions, moments, time_courses)
