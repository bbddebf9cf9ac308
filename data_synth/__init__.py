"""Synthetic data with known ground truth: surfaces, EEG sources and noise models."""
