"""m2r's benchmarks: each one runs its baseline and m2r side by side in the same run and prints ratios.

    .venv/bin/python -m bench.run [--quick] [--only NAME[,NAME]] [--out docs/benchmarks.md]

See bench/run.py for the list and docs/benchmarks.md for the last results. Nothing here is collected by
pytest and no timing is asserted in `make test`.
"""
