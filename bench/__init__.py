"""The maintained benchmarks, run from the repository root as `python -m bench.NAME --help`; each writes one
canonical results file, bench/results/NAME.json. The paper-table reproductions are in bench.paper."""
