"""Core speed benchmark (same as ``cortexflow bench``): python benchmarks/bench_core.py [--json]."""
import sys

from cortexflow.app.bench import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
