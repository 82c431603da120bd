"""`m2r ingest`: validate, dedupe and write every station's demonstrations as MCAP shards with a catalog.

One module per idea:

    settings.py      the [ingest] section
    validate.py      pure checks of one sample: key, size, schema, decoding, header, clock
    episode.py       per-episode state: received seqs, duplicates, gaps, completeness
    shard_writer.py  one MCAP file per episode (zstd for data chunks, none for JPEG chunks)
    shard_reader.py  reading a shard back (messages per stream, metadata)
    catalog.py       the SQLite catalog of committed episodes
    recovery.py      rebuilding `*.partial` files after a crash
    items.py         what the writer thread receives, and the Transport it needs of the network
    ingestor.py      the writer thread's logic, free of Zenoh: accept, dedupe, resend, commit, abandon
    commit.py        an episode → its catalog record; a finished shard without a row → its record
    inbox.py         the byte-bounded queue between Zenoh's callbacks and the writer thread
    counters.py      counters, IngestStatus, rate-limited reject logging
    service.py       the process: Zenoh session, subscribers, queries, acks, status, signals
    verify.py        re-reading shards against the catalog (`m2r shards verify`)
    cli.py, shards_cli.py  the `m2r ingest` and `m2r shards` commands

The delivery protocol it implements is docs/delivery.md.
"""
