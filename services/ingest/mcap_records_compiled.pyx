# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""mcap_records.Batch compiled: a chunk's records framed straight into one reused buffer, indexed in C.

The Python Batch (mcap_records.py) is the reference and the fallback; this one writes the same bytes
(tests/ingest/test_shard_format.py runs every shard test on both; test_mcap_records_compiled.py
compares their records, indexes and files byte for byte). What it saves, per message: the record
header as a new bytes object and two list appends; per chunk: the join of those parts into a new buffer
(page faults on fresh memory: a tenth of the shard writer's CPU, measured), and the index read back from
the headers with numpy. The writer needs about half the CPU it did (bench/disk.py runs both).

A `Batch` is the open chunk of one ShardWriter: `add` frames a record into its `Records` (the record
header written in place, the data copied after it, its channel, log_time and offset noted), and
`take` hands that `Records` over as the closed chunk and starts a new one. `Records` exposes its bytes
through the buffer protocol, so zlib, zstandard, hashlib and the file read them where they are; once
the chunk is written (`release`), it goes back to a small pool, so the next chunk fills memory that is
already mapped.
"""

from cpython.buffer cimport PyBUF_WRITABLE, PyBuffer_FillInfo, PyBuffer_Release, PyObject_GetBuffer
from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE
from libc.stdint cimport uint8_t, uint16_t, uint32_t, uint64_t
from libc.stdlib cimport free, malloc, realloc
from libc.string cimport memcpy, memset

import sys

from services.ingest.mcap_records import MESSAGE_FIXED, MESSAGE_HEADER, ChunkIndexing

if sys.byteorder != "little":  # the headers are written with memcpy; the Python Batch runs instead
    raise ImportError("mcap_records_compiled writes little-endian records on little-endian machines only")

cdef Py_ssize_t HEAD = MESSAGE_HEADER.size  # opcode u8, length u64, channel u16, sequence u32, 2 × u64
cdef uint64_t FIXED = MESSAGE_FIXED
cdef uint8_t OPCODE_MESSAGE = 0x05
cdef uint8_t OPCODE_MESSAGE_INDEX = 0x07
cdef Py_ssize_t INDEX_HEAD = 1 + 8 + 2 + 4  # MessageIndex: opcode, record length, channel, entries' length
assert HEAD == 31 and MESSAGE_HEADER.format == "<BQHIQQ", "keep Batch's framing in step with MESSAGE_HEADER"

POOL_SIZE = 8  # written chunks' buffers kept for reuse: as many are taken as given back, so a few suffice
cdef list _pool = []


cdef inline void _put(char *at, uint64_t v, int nbytes) noexcept nogil:
    memcpy(at, &v, nbytes)  # little-endian (checked at import): the low bytes first


cdef class Records:
    """The records of one chunk in one buffer, with what its index needs; read through the buffer protocol."""

    def __cinit__(self):
        self.buf = NULL
        self.channels = NULL
        self.times = NULL
        self.offsets = NULL

    def __dealloc__(self):
        free(self.buf)
        free(self.channels)
        free(self.times)
        free(self.offsets)

    cdef char *reserve(self, uint16_t channel, uint64_t log_time, Py_ssize_t n) except NULL:
        """Room for one record of `n` bytes at the end, noted in the index; where its bytes go."""
        cdef Py_ssize_t need = self.size + n, cap, slots
        cdef void *grown
        if self.exports:
            raise BufferError("a chunk's records are being read: they cannot grow")
        if need > self.capacity:
            cap = max(need, 2 * self.capacity, 1 << 16)
            grown = realloc(self.buf, cap)
            if grown == NULL:
                raise MemoryError()
            self.buf, self.capacity = <char *>grown, cap
        if self.count == self.slots:
            slots = max(2 * self.slots, 1024)
            grown = realloc(self.channels, slots * sizeof(uint16_t))
            if grown == NULL:
                raise MemoryError()
            self.channels = <uint16_t *>grown
            grown = realloc(self.times, slots * sizeof(uint64_t))
            if grown == NULL:
                raise MemoryError()
            self.times = <uint64_t *>grown
            grown = realloc(self.offsets, slots * sizeof(uint64_t))
            if grown == NULL:
                raise MemoryError()
            self.offsets, self.slots = <uint64_t *>grown, slots
        self.channels[self.count] = channel
        self.times[self.count] = log_time
        self.offsets[self.count] = self.size
        self.count += 1
        cdef char *at = self.buf + self.size
        self.size = need
        return at

    def __len__(self):
        return self.size

    def __getbuffer__(self, Py_buffer *view, int flags):
        if flags & PyBUF_WRITABLE:
            raise BufferError("a chunk's records are read-only")
        PyBuffer_FillInfo(view, self, self.buf, self.size, 1, flags)
        self.exports += 1

    def __releasebuffer__(self, Py_buffer *view):
        self.exports -= 1

    @property
    def messages(self):
        return self.count

    def indexing(self):
        """The chunk's MessageIndex records and ChunkIndex figures, as mcap_records.message_indexes reads
        them off the headers: a channel's entries in record order, channels ascending."""
        cdef Py_ssize_t i, n, ch, channels = 0
        cdef uint64_t start = <uint64_t>-1, end = 0, t
        cdef Py_ssize_t *counts
        cdef Py_ssize_t *fill
        cdef char *out
        cdef bytes record
        if self.count == 0:
            raise ValueError("a chunk's headers must be one or more Message record headers")
        for i in range(self.count):
            channels = max(channels, self.channels[i] + 1)
            t = self.times[i]
            start = min(start, t)
            end = max(end, t)
        counts = <Py_ssize_t *>malloc(2 * channels * sizeof(Py_ssize_t))
        if counts == NULL:
            raise MemoryError()
        fill = counts + channels
        indexes, tallies = [], []
        try:
            memset(counts, 0, channels * sizeof(Py_ssize_t))
            for i in range(self.count):
                counts[self.channels[i]] += 1
            outs = {}
            for ch in range(channels):
                n = counts[ch]
                if n:
                    record = PyBytes_FromStringAndSize(NULL, INDEX_HEAD + 16 * n)
                    out = PyBytes_AS_STRING(record)
                    out[0] = <char>OPCODE_MESSAGE_INDEX
                    _put(out + 1, 2 + 4 + 16 * n, 8)
                    _put(out + 9, ch, 2)
                    _put(out + 11, 16 * n, 4)
                    outs[ch] = record
                    indexes.append((ch, record))
                    tallies.append((ch, n))
                fill[ch] = 0
            for i in range(self.count):  # record order within each channel
                ch = self.channels[i]
                out = PyBytes_AS_STRING(outs[ch]) + INDEX_HEAD + 16 * fill[ch]
                fill[ch] += 1
                _put(out, self.times[i], 8)
                _put(out + 8, self.offsets[i], 8)
        finally:
            free(counts)
        return ChunkIndexing(indexes, tallies, self.count, start, end, self.size)

    def records(self):
        return self

    def release(self):
        """The chunk is written: its buffer may be reused (unless something still reads it; an empty
        batch's Records, which never had one, is not kept)."""
        if self.buf != NULL and self.exports == 0 and len(_pool) < POOL_SIZE:
            self.size = self.count = 0
            _pool.append(self)


def pooled():
    """How many buffers the pool holds (for the tests)."""
    return len(_pool)


cdef Records _fresh(Py_ssize_t limit):
    """An empty Records from the pool, or a new one with room for a chunk of `limit` bytes (allocated, not
    touched: no record copied again as it grows, and no memory resident before it is written)."""
    if _pool:
        return _pool.pop()
    cdef Records records = Records()
    cdef Py_ssize_t capacity = min(limit, 1 << 24) + (1 << 16)  # larger chunks grow as they fill
    records.buf = <char *>malloc(capacity)
    if records.buf == NULL:
        raise MemoryError()
    records.capacity = capacity
    return records


cdef class Batch:
    """The chunk being filled: mcap_records.Batch's contract (see there), compiled."""

    def __init__(self, Py_ssize_t limit, on_full, *, multipart=False):
        self.limit = limit  # `add` calls on_full(self) once the records reach it
        self.on_full = on_full
        # None until the first record: a taken batch holds no buffer (a finished shard's writer keeps its
        # batches until the garbage collector breaks the writer ↔ on_full cycle)
        self.records = None

    cdef char *_record(self, uint16_t channel, uint32_t sequence, uint64_t log_time, Py_ssize_t n) except NULL:
        """A record of `n` data bytes at the end, its header written (MESSAGE_HEADER's layout); where its
        data goes."""
        if self.records is None:
            self.records = _fresh(self.limit)
        cdef char *at = self.records.reserve(channel, log_time, HEAD + n)
        at[0] = <char>OPCODE_MESSAGE
        _put(at + 1, FIXED + <uint64_t>n, 8)
        _put(at + 9, channel, 2)
        _put(at + 11, sequence, 4)
        _put(at + 15, log_time, 8)
        _put(at + 23, log_time, 8)
        return at + HEAD

    cdef int add_bytes(self, uint16_t channel, uint32_t sequence, uint64_t log_time, bytes data) except -1:
        cdef Py_ssize_t n = PyBytes_GET_SIZE(data)
        memcpy(self._record(channel, sequence, log_time, n), PyBytes_AS_STRING(data), n)
        if self.records.size >= self.limit:
            self.on_full(self)
        return 0

    def add(self, uint16_t channel, uint32_t sequence, uint64_t log_time, data):
        """One record whose data is `data` (bytes, or anything with the buffer protocol)."""
        if type(data) is bytes:
            self.add_bytes(channel, sequence, log_time, data)
        else:
            self.add_parts(channel, sequence, log_time, (data,))
            if self.records is not None and self.records.size >= self.limit:
                self.on_full(self)

    def add_parts(self, uint16_t channel, uint32_t sequence, uint64_t log_time, tuple parts):
        """One record whose data is the concatenation of `parts`; no limit check (the caller closes)."""
        cdef Py_ssize_t n = 0
        cdef Py_buffer view
        for part in parts:
            n += len(part)
        cdef char *at = self._record(channel, sequence, log_time, n)
        for part in parts:
            if type(part) is bytes:
                memcpy(at, PyBytes_AS_STRING(part), PyBytes_GET_SIZE(part))
                at += PyBytes_GET_SIZE(part)
            else:
                PyObject_GetBuffer(part, &view, 0)
                try:
                    memcpy(at, view.buf, view.len)
                    at += view.len
                finally:
                    PyBuffer_Release(&view)

    @property
    def size(self):
        return 0 if self.records is None else self.records.size

    @property
    def messages(self):
        return 0 if self.records is None else self.records.count

    def take(self):
        """The records so far, as the closed chunk (a `Records`); the batch starts empty."""
        taken, self.records = self.records, None
        return Records() if taken is None else taken
