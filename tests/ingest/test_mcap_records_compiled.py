"""The compiled open chunk (mcap_records_compiled.pyx) against the reference Batch: the same bytes, the
same index, and a reused buffer that nothing can read while it is overwritten."""

from __future__ import annotations

import gc
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.ingest import mcap_records, shard_writer
from services.ingest import mcap_records_compiled as compiled  # `make setup` builds it
from services.ingest.mcap_records import ChunkJob
from tests.ingest.fake_master import build_episode
from tests.ingest.test_shard_format import COUNTS, write

RECORD = st.tuples(
    st.integers(0, 2**16 - 1),  # channel
    st.integers(0, 2**32 - 1),  # sequence
    st.integers(0, 2**64 - 1),  # log_time
    st.lists(st.binary(max_size=40), min_size=1, max_size=3),  # the data, in parts
)


def test_the_shard_writer_takes_the_compiled_form() -> None:
    assert shard_writer.Batch is compiled.Batch


@settings(max_examples=200, deadline=None)
@given(st.lists(RECORD, min_size=1, max_size=60), st.booleans())
def test_records_and_index_are_the_reference_batchs(records, multipart) -> None:
    full = []  # on_full's calls: which form, after how many records
    reference = mcap_records.Batch(200, lambda b: full.append(("python", b.messages)), multipart=multipart)
    fast = compiled.Batch(200, lambda b: full.append(("compiled", b.messages)))
    for channel, sequence, log_time, parts in records:
        for batch in (reference, fast):
            if multipart:
                batch.add_parts(channel, sequence, log_time, tuple(parts))
            else:
                batch.add(channel, sequence, log_time, b"".join(parts))
    assert (fast.size, fast.messages) == (reference.size, reference.messages)
    calls = {form: [n for f, n in full if f == form] for form in ("python", "compiled")}
    assert calls["compiled"] == calls["python"]  # on_full after the same records
    want, got = reference.take(), fast.take()
    assert bytes(got.records()) == want.records()
    assert got.indexing() == want.indexing()
    assert fast.messages == 0 and fast.size == 0


def test_both_forms_write_the_same_file(tmp_path: Path, monkeypatch) -> None:
    episode = build_episode("st-1", COUNTS)
    # chunks closed mid-stream (small) and only at finish (1 MiB); buffers grown, taken and reused
    for chunk_bytes in (300, 4096, 1 << 20):
        files = []
        for batch in (compiled.Batch, mcap_records.Batch):
            monkeypatch.setattr(shard_writer, "Batch", batch)
            path = tmp_path / f"{batch.__module__}-{chunk_bytes}.mcap"
            write(path.with_suffix(".partial"), episode, chunk_bytes).finish({"k": "v"}, path)
            files.append(path.read_bytes())
        assert files[0] == files[1], chunk_bytes


def test_a_buffer_still_being_read_is_not_reused() -> None:
    batch = compiled.Batch(1 << 20, None)
    batch.add(1, 2, 3, b"abc")
    records = batch.take()
    view = memoryview(records)
    with pytest.raises(TypeError, match="read-only"):
        view[0:1] = b"x"
    records.release()  # a view is alive: not pooled
    again = compiled.Batch(1 << 20, None)
    again.add(1, 2, 3, b"zzzzzzzz")
    assert (
        bytes(view)
        == mcap_records.MESSAGE_HEADER.pack(5, mcap_records.MESSAGE_FIXED + 3, 1, 2, 3, 3) + b"abc"
    )
    view.release()


def test_a_chunk_job_gives_its_buffer_back_only_once_it_is_done() -> None:
    batch = compiled.Batch(1 << 20, None)
    for i in range(100):
        batch.add(1 + i % 3, i, 1000 + i, bytes(50))
    data = batch.take()
    want = bytes(data)
    job = ChunkJob(0, False, data)
    job.encode()
    assert job.data is data and zlib.crc32(want) == zlib.crc32(job.data)
    job.release()  # written: the buffer goes back to the pool, and the job lets go of it
    assert job.data is None
    gc.collect()
    compressed = compiled.Batch(1 << 20, None)
    compressed.add(1, 0, 0, bytes(10))
    job = ChunkJob(1, True, compressed.take())
    job.encode()  # compressed: the records' buffer is given back at once, the job keeps the zstd bytes
    assert job.closed is None and isinstance(job.data, bytes)


def _drain_pool() -> list:
    """Take every pooled buffer (returned, to keep them out of the pool)."""
    held = []
    while compiled.pooled():
        batch = compiled.Batch(1 << 20, None)
        batch.add(1, 0, 0, b"x")
        held.append(batch)
    return held


def test_written_and_discarded_chunks_give_their_buffers_back(tmp_path: Path) -> None:
    episode = build_episode("st-1", COUNTS)
    held = _drain_pool()
    write(tmp_path / "a.mcap.partial", episode, chunk_bytes=4096).finish({}, tmp_path / "a.mcap")
    assert compiled.pooled() > 0  # the written chunks' buffers, for the next chunks
    held += _drain_pool()
    writer = write(tmp_path / "b.mcap.partial", episode, chunk_bytes=1 << 22)  # nothing closed yet
    writer.discard()
    assert compiled.pooled() == 2  # both open chunks' buffers, without waiting for the collector
    assert not writer.path.exists() and held
    compiled.Batch(1 << 20, None).take().release()  # an empty batch's records: no buffer to keep
    assert compiled.pooled() == 2
