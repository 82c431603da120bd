"""What pyproject.toml cannot say without an experimental setuptools table: the ingest's compiled parts.

services/ingest/batch_compiled.pyx (the batch loop) and mcap_records_compiled.pyx (the open chunk's
framing, which the loop cimports), built by Cython (pinned in pyproject.toml's build requirements) at
install. Optional: where they cannot be compiled (no C compiler) the install goes on, and the ingest runs
the same rules in Python (services/ingest/batch.py, mcap_records.Batch) and says so when it starts.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(f"services.ingest.{name}", [f"services/ingest/{name}.pyx"], optional=True)
        for name in ("mcap_records_compiled", "batch_compiled")
    ]
)
