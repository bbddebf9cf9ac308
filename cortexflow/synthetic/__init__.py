"""Synthetic data with ground truth that the package itself generates.

The ``[synthetic]`` section of a pipeline and ``cortexflow demo`` simulate EEG from
current dipoles in a sphere head (:mod:`.eeg`); ``cortexflow bench`` samples
spheres (:mod:`.sphere`). Test-only surfaces (folded spheres, mesh references)
live in the repository's ``data_synth`` package.
"""
from .eeg import (HEAD_MODELS, SphereHead, SyntheticEEG, fsaverage5_cortex, fsaverage_montage, simulate_eeg,
                  sphere_leadfield)
from .sphere import sphere_points

__all__ = ["HEAD_MODELS", "SphereHead", "SyntheticEEG", "fsaverage5_cortex", "fsaverage_montage", "simulate_eeg",
           "sphere_leadfield", "sphere_points"]
