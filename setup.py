"""What pyproject.toml cannot say without an experimental setuptools table: the ingest's compiled batch loop.

services/ingest/batch_compiled.pyx, built by Cython (pinned in pyproject.toml's build requirements) at
install. Optional: where it cannot be compiled (no C compiler) the install goes on, and the ingest runs
the same rules in Python (services/ingest/batch.py) and says so when it starts.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("services.ingest.batch_compiled", ["services/ingest/batch_compiled.pyx"], optional=True)
    ]
)
