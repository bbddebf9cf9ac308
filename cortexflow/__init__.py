"""cortexflow: intrinsic, edge-preserving regularization of maps on implicit manifolds.

Level-set (implicit) Beltrami and p-harmonic flows of Shafrir, Sochen and Deriche on
narrow bands of regular grids in R^n, for domains of any dimension and codimension,
with the stages a lab needs around them (cortex meshes, EEG sensors, HDF5 output).
"""
__version__ = "0.1.0"
