"""`m2r ingest`: validate, dedupe and write every station's demonstrations as MCAP shards with a catalog.

One module per idea:

    settings.py      the [ingest] section
    validate.py      pure checks of one sample: key, size, schema, decoding, header, clock
    episode.py       per-episode state: received seqs, duplicates, gaps, completeness
    mcap_records.py  the bytes of a shard: channel layout, MCAP records framed with struct, chunks and
                     their codec (zstd for data chunks, none for JPEG chunks)
    shard_writer.py  one MCAP file per episode: opened, chunks encoded and appended in order by shard
                     I/O threads, writeback, finish (fsync, rename), sha256
    shard_reader.py  reading a shard back (messages per stream, metadata)
    catalog.py       the SQLite catalog of committed episodes
    recovery.py      rebuilding `*.partial` files after a crash
    items.py         what the writer thread receives, and the Transport it needs of the network
    ingestor.py      the writer thread's logic, free of Zenoh: accept rule by rule, dedupe, resend,
                     commit, abandon
    batch.py         its batched path: the common live sample checked and stored inline, per-key cache,
                     counters once per batch
    commit.py        an episode → its catalog record; the durable steps and the Ack (commit threads);
                     a finished shard without a row → its record
    inbox.py         the queue of callback items (replies, liveliness) and commit outcomes
    counters.py      counters, IngestStatus, rate-limited reject logging
    service.py       the process: Zenoh session, the demo streams' FIFO channel drained in batches,
                     queries, status, signals
    verify.py        re-reading shards against the catalog (`m2r shards verify`)
    cli.py, shards_cli.py  the `m2r ingest` and `m2r shards` commands

The delivery protocol it implements is docs/delivery.md.
"""
