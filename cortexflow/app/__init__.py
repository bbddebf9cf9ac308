"""The application layer: the ``cortexflow`` command, the demo and the benchmarks.

It composes the stages (:mod:`cortexflow.pipeline`, :mod:`cortexflow.io`, ...);
nothing below it imports from here.
"""
