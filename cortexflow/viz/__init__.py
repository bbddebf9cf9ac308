"""Presentation of results: PNG figures of surface maps and diagnostics, the HTML report of a run.

Everything here reads plain arrays or a cortexflow HDF5 file; pipelines call it at the
end of a run, the command line and the demo through them.
"""
