"""m2r services: one package per process (master, ingest, trainer, robot) plus shared plumbing."""
