"""Synthetic EEG with ground truth: the package's own simulator (:mod:`cortexflow.synthetic.eeg`).

Pipelines and the demo simulate EEG too, so the forward models live in the package;
this module keeps the ``data_synth`` name the tests and benchmarks use.
"""
from cortexflow.synthetic.eeg import *  # noqa: F401,F403
from cortexflow.synthetic.eeg import __all__  # noqa: F401
