"""Held-out-sensor accuracy of the sensor-to-surface interpolation methods.

Two studies on a real 64-channel montage (biosemi64 names at MNE's fsaverage_1005
positions):

1. Real spherical harmonics Y_lm, degrees 1-4, sampled at the sensors (directions from
   the centre of the sphere fitted to them); leave-one-out relative RMS error per method
   and degree (mean over the orders m).
2. Synthetic EEG from random dipoles normal to fsaverage5's pial surface, through MNE's
   four-shell sphere and a homogeneous sphere, with white sensor noise; leave-one-out
   predictions from the noisy data against the noise-free potentials at the held-out
   sensors (relative error over all sensors and samples; median over trials).
3. The surface methods on finer and finer scalp meshes (degree-2 harmonics).

The surface methods run on the scalp sphere (an icosphere of the fitted sphere) and, for
the dipoles, also on the pial surface itself.  Prints a table and one JSON line per
result; writes the figure with ``--figure``.

    python benchmarks/sensor_accuracy.py --figure docs/figures/sensor_accuracy.png
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cortexflow.sensors import fit_sphere, leave_one_out
from data_synth.eeg import fsaverage5_cortex, fsaverage_montage, simulate_eeg
from data_synth.surfaces import icosphere, real_spherical_harmonic

# (label, method, parameters)
METHODS = [
    ("spline", "spline", {}),
    ("spline lambda=0", "spline", {"regularization": 0.0}),
    ("surface-biharmonic", "surface-biharmonic", {}),
    ("surface-harmonic", "surface-harmonic", {}),
    ("idw", "idw", {}),
    ("nearest", "nearest", {}),
]
DEGREES = (1, 2, 3, 4)


def harmonics_study(montage, V, F):
    center = fit_sphere(montage.positions)[0]
    lm = [(l, m) for l in DEGREES for m in range(-l, l + 1)]
    Y = np.stack([real_spherical_harmonic(l, m, montage.positions, center) for l, m in lm], axis=1)
    degree = np.array([l for l, _ in lm])
    rows = []
    for label, method, params in METHODS:
        P = leave_one_out(montage, Y, method, vertices=V, faces=F, surface_unit="m", **params)
        err = np.sqrt(((P - Y) ** 2).mean(axis=0) / (Y**2).mean(axis=0))
        rows.append((label, [float(err[degree == l].mean()) for l in DEGREES]))
    return rows


def refinement_study(montage, subdivisions=(3, 4, 5)):
    """Surface methods on finer and finer scalp spheres (degree-2 harmonics)."""
    center, radius, _ = fit_sphere(montage.positions)
    Y = np.stack([real_spherical_harmonic(2, m, montage.positions, center) for m in range(-2, 3)], axis=1)
    rows = []
    for sub in subdivisions:
        V, F = icosphere(sub, radius, center)
        errs = {}
        for method in ("surface-harmonic", "surface-biharmonic"):
            P = leave_one_out(montage, Y, method, vertices=V, faces=F, surface_unit="m")
            errs[method] = float(np.sqrt(((P - Y) ** 2).mean(axis=0) / (Y**2).mean(axis=0)).mean())
        rows.append((len(V), errs))
    return rows


def dipole_study(montage, scalp, pial, model, noise, n_trials, n_dipoles):
    surfaces = {"scalp": scalp, "pial": pial}
    errors = {}
    for trial in range(n_trials):
        eeg = simulate_eeg(montage, n_dipoles=n_dipoles, n_times=100, noise=noise, model=model, seed=trial)
        for label, method, params in METHODS:
            for name, (V, F, unit) in surfaces.items():
                if name == "pial" and not method.startswith("surface-"):
                    continue
                key = label if name == "scalp" else f"{label} (pial)"
                P = leave_one_out(montage, eeg.signals.data, method, vertices=V, faces=F, surface_unit=unit, **params)
                errors.setdefault(key, []).append(np.linalg.norm(P - eeg.clean) / np.linalg.norm(eeg.clean))
        errors.setdefault("noise floor", []).append(np.linalg.norm(eeg.signals.data - eeg.clean)
                                                   / np.linalg.norm(eeg.clean))
    return {k: float(np.median(v)) for k, v in errors.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10, help="random dipole configurations per model")
    parser.add_argument("--dipoles", type=int, default=3, help="dipoles per configuration")
    parser.add_argument("--noise", type=float, default=0.1e-6, help="sensor noise standard deviation (V)")
    parser.add_argument("--figure", help="write the figure (PNG) here")
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    montage = fsaverage_montage()
    center, radius, residual = fit_sphere(montage.positions)
    Vs, Fs = icosphere(4, radius, center)
    Vp, Fp = fsaverage5_cortex("pial")
    print(f"montage: {montage.source}, {len(montage)} channels; fitted sphere radius {radius * 1e3:.1f} mm, "
          f"RMS residual {residual * 1e3:.1f} mm; scalp mesh {len(Vs)} vertices, pial {len(Vp)} vertices")

    print("\nLeave-one-out relative RMS error, spherical harmonics (mean over orders m)")
    print(f"{'method':<22}" + "".join(f"{'l=' + str(l):>9}" for l in DEGREES))
    harm = harmonics_study(montage, Vs, Fs)
    for label, errs in harm:
        print(f"{label:<22}" + "".join(f"{e:>9.4f}" for e in errs))
        for l, e in zip(DEGREES, errs):
            print(json.dumps({"study": "harmonics", "method": label, "degree": l, "loo_rel_rms": round(e, 6)}))

    print("\nSurface methods under mesh refinement (degree 2, scalp icosphere)")
    print(f"{'vertices':>9}{'harmonic':>11}{'biharmonic':>12}")
    for n_vert, errs in refinement_study(montage):
        print(f"{n_vert:>9}{errs['surface-harmonic']:>11.4f}{errs['surface-biharmonic']:>12.4f}")
        for method, e in errs.items():
            print(json.dumps({"study": "refinement", "method": method, "degree": 2, "n_vertices": n_vert,
                              "loo_rel_rms": round(e, 6)}))

    dip = {}
    for model in ("mne-sphere", "homogeneous"):
        dip[model] = dipole_study(montage, (Vs, Fs, "m"), (Vp, Fp, "mm"), model, args.noise, args.trials,
                                  args.dipoles)
    print(f"\nSynthetic dipoles: median over {args.trials} trials of {args.dipoles} dipoles, noise "
          f"{args.noise * 1e6:g} uV; held-out relative error against noise-free potentials")
    print(f"{'method':<30}{'mne-sphere':>12}{'homogeneous':>13}")
    for key in dip["mne-sphere"]:
        print(f"{key:<30}{dip['mne-sphere'][key]:>12.4f}{dip['homogeneous'][key]:>13.4f}")
        for model in dip:
            print(json.dumps({"study": "dipoles", "method": key, "model": model, "noise_V": args.noise,
                              "trials": args.trials, "median_loo_rel_error": round(dip[model][key], 6)}))
    print(f"\n{time.perf_counter() - t0:.1f} s")

    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
        for label, errs in harm:
            ax1.semilogy(DEGREES, errs, "o-", label=label)
        ax1.set_xticks(DEGREES)
        ax1.set_xlabel("spherical harmonic degree l")
        ax1.set_ylabel("leave-one-out relative RMS error")
        ax1.set_title(f"Harmonics at {len(montage)} fsaverage_1005 sensors")
        ax1.grid(True, which="both", alpha=0.3)
        ax1.legend(fontsize=8)
        keys = list(dip["mne-sphere"])
        x = np.arange(len(keys))
        for k, model in enumerate(dip):
            ax2.bar(x + (k - 0.5) * 0.4, [dip[model][key] for key in keys], 0.4, label=model)
        ax2.set_xticks(x, keys, rotation=45, ha="right", fontsize=8)
        ax2.set_ylabel("held-out relative error (median)")
        ax2.set_title(f"Dipoles on fsaverage5, noise {args.noise * 1e6:g} uV")
        ax2.legend(fontsize=8)
        ax2.grid(True, axis="y", alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.figure, dpi=120)
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
