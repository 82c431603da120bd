"""`m2r dashboard`: the live rerun view of every station's demonstration streams and the ingest's counters."""
