# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""BatchPath.handle_samples compiled: batch.py's rules for the common case, without its per-message objects.

(And batch.drain, the loop that takes the samples out of the subscriber's channel: the same code,
compiled, 15-20 % cheaper a sample.)

batch.py's loop is the reference and the fallback (a build without a C compiler runs it); this one
applies the same rules in the same order and stores the same bytes. tests/ingest/test_batch.py runs
every batch test on both and compares them sample by sample.

Where the time went in the Python loop (docs/benchmarks.md §1): compiled as it was, it ran no faster, so
the interpreter's dispatch is not the cost; the objects are. Per message it made a upb message and six
header fields as Python objects, a struct-packed record header through a method call, and boxed ints
for every comparison. Here:

- The header is read off the wire directly (`_read_envelope`): the top level of the message walked
  field by field, so its framing is checked as upb checks it, and the Header's six fields read where
  they lie. Anything this reader does not take the plain way goes to the reference path, where upb
  decides: a header given twice (protobuf would merge them); a string field given twice (upb checks
  every copy's UTF-8); a known field with another wire type; groups; a bad varint or length; an
  episode uid that is not UTF-8. So the fast path can only be stricter than upb, never looser.
- Stereo frames, whose JPEGs the shard writer takes apart, are still decoded whole by upb.
- The record goes into the writer's open data batch through the compiled batch's C method
  (mcap_records_compiled.pyx), with no Python call or object in between.
- Stamps are compared as C integers; Python ints are made only for what is stored.
"""

from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE
from cpython.unicode cimport PyUnicode_AsUTF8AndSize
from libc.stdint cimport int64_t, uint8_t, uint16_t, uint32_t, uint64_t
from libc.string cimport memcmp

from google.protobuf.message import DecodeError

from services.ingest.mcap_records_compiled cimport Batch

cdef uint64_t MAX_TAG = 0xFFFFFFFF  # upb: a tag is a 32-bit varint
INT64_MAX = (1 << 63) - 1


cdef struct Head:  # m2r.v1.Header as it lies in the payload (strings point into it)
    const char *station
    Py_ssize_t station_len
    const char *uid
    Py_ssize_t uid_len
    uint64_t stream
    uint64_t seq
    int64_t mono
    int64_t wall


cdef inline const uint8_t *_varint(const uint8_t *p, const uint8_t *end, uint64_t *out) noexcept nogil:
    """A varint of at most 10 bytes, as upb reads one; NULL if it is longer or runs past `end`."""
    cdef uint64_t v = 0
    cdef int shift = 0
    cdef uint8_t b
    while p < end and shift <= 63:
        b = p[0]
        p += 1
        v |= <uint64_t>(b & 0x7F) << shift
        if b < 0x80:
            out[0] = v
            return p
        shift += 7
    return NULL


cdef inline const uint8_t *_tag(const uint8_t *p, const uint8_t *end, uint64_t *field, uint64_t *wire) noexcept nogil:
    """A field's tag; NULL where upb would reject it (longer than 32 bits, field number 0)."""
    cdef uint64_t tag
    p = _varint(p, end, &tag)
    if p == NULL or tag > MAX_TAG or tag < 8:
        return NULL
    field[0] = tag >> 3
    wire[0] = tag & 7
    return p


cdef inline const uint8_t *_length(const uint8_t *p, const uint8_t *end, uint64_t *n) noexcept nogil:
    """A length-delimited field's length, checked to lie within `end`."""
    p = _varint(p, end, n)
    if p == NULL or n[0] > <uint64_t>(end - p):
        return NULL
    return p


cdef inline const uint8_t *_skip(const uint8_t *p, const uint8_t *end, uint64_t wire) noexcept nogil:
    """Past a field this reader does not use (upb keeps it as unknown without looking inside)."""
    cdef uint64_t n
    if wire == 0:
        return _varint(p, end, &n)
    if wire == 1:
        return p + 8 if end - p >= 8 else NULL
    if wire == 2:
        p = _length(p, end, &n)
        return NULL if p == NULL else p + n
    if wire == 5:
        return p + 4 if end - p >= 4 else NULL
    return NULL  # groups (3, 4) and invalid wire types: upb decides, on the reference path


cdef bint _read_header(const uint8_t *p, const uint8_t *end, Head *h) noexcept nogil:
    """The Header's fields (proto3: absent is zero or empty; a number given twice, the last counts; a
    string given twice is left to upb)."""
    cdef uint64_t field, wire, v
    cdef int strings_seen = 0  # bit 1: station, bit 2: episode_uid
    h.station = <const char *>p
    h.uid = <const char *>p
    h.station_len = 0
    h.uid_len = 0
    h.stream = 0
    h.seq = 0
    h.mono = 0
    h.wall = 0
    while p < end:
        p = _tag(p, end, &field, &wire)
        if p == NULL:
            return False
        if field <= 2:
            # A string given twice: upb checks every copy's UTF-8, the loop only the last one's.
            if wire != 2 or strings_seen & field:
                return False
            strings_seen |= field
            p = _length(p, end, &v)
            if p == NULL:
                return False
            if field == 1:
                h.station = <const char *>p
                h.station_len = <Py_ssize_t>v
            else:
                h.uid = <const char *>p
                h.uid_len = <Py_ssize_t>v
            p += v
        elif field <= 6:
            if wire != 0:
                return False
            p = _varint(p, end, &v)
            if p == NULL:
                return False
            if field == 3:
                h.stream = v
            elif field == 4:
                h.seq = v
            elif field == 5:
                h.mono = <int64_t>v
            else:
                h.wall = <int64_t>v
        else:
            p = _skip(p, end, wire)
            if p == NULL:
                return False
    return True


cdef bint _read_envelope(const uint8_t *p, const uint8_t *end, Head *h) noexcept nogil:
    """Field 1 of a stream message (its Header, given once) and well-formed framing of all the others."""
    cdef uint64_t field, wire, n
    cdef bint found = False
    while p < end:
        p = _tag(p, end, &field, &wire)
        if p == NULL:
            return False
        if field == 1:
            if wire != 2 or found:
                return False
            p = _length(p, end, &n)
            if p == NULL or not _read_header(p, p + n, h):
                return False
            p += n
            found = True
        else:
            p = _skip(p, end, wire)
            if p == NULL:
                return False
    return found


def read_header(bytes payload not None):
    """The header fields this reader takes from a stream message, or None where it leaves it to upb
    (station, episode_uid, stream, seq, capture_mono_ns, capture_wall_ns); for the tests."""
    cdef Head h
    cdef const uint8_t *p = <const uint8_t *>PyBytes_AS_STRING(payload)
    if not _read_envelope(p, p + PyBytes_GET_SIZE(payload), &h):
        return None
    return (h.station[:h.station_len], h.uid[:h.uid_len], h.stream, h.seq, h.mono, h.wall)


def drain(recv, Py_ssize_t max_samples, Py_ssize_t max_bytes):
    """batch.drain_reference, compiled."""
    cdef list batch = []
    cdef Py_ssize_t nbytes = 0
    while len(batch) < max_samples and nbytes < max_bytes:
        sample = recv()
        if sample is None:
            return batch, nbytes, False
        payload = sample.payload.to_bytes()
        nbytes += len(payload)
        batch.append((str(sample.key_expr), sample.encoding, payload))  # a string only if needed
    return batch, nbytes, True


def handle_samples(self, samples):
    """BatchPath.handle_samples (batch.py), compiled: the same contract, rules and results."""
    cdef dict routes = self._routes
    cdef dict open_ = self._open
    cdef Py_ssize_t max_bytes = self._limits.max_payload_bytes
    # (a Python int first: a clock or tolerance that puts it past int64 makes every stamp acceptable)
    cdef int64_t latest_ok = min(self._wall_ns() + self._limits.future_tolerance_ns, INT64_MAX)
    cdef dict done = {}  # _Open → [messages, bytes] stored inline, not yet accounted
    cdef object walls = self.stored_walls
    cdef tuple route
    cdef Head h
    cdef const uint8_t *p
    cdef const char *station_utf8
    cdef Py_ssize_t station_len, n
    cdef int64_t first_wall, last_wall, first_mono, last_mono
    cdef list parts, acc
    for key, encoding, payload in samples:
        found = routes.get(key)
        if found is None:
            found = self._route(key)
        route = <tuple>found  # a _Route: a tuple subclass, read as a tuple
        # station, stream, enum, channel, encoding, decode, whole (batch._Route)
        if type(payload) is bytes and route[4] == encoding and PyBytes_GET_SIZE(payload) <= max_bytes:
            n = PyBytes_GET_SIZE(payload)
            p = <const uint8_t *>PyBytes_AS_STRING(payload)
            station_utf8 = PyUnicode_AsUTF8AndSize(route[0], &station_len)
            if (
                _read_envelope(p, p + n, &h)
                and h.station_len == station_len
                and memcmp(h.station, station_utf8, station_len) == 0
                and h.stream == <uint64_t>(<long long>route[2])
                and 0 < h.wall <= latest_ok
            ):
                try:
                    uid = h.uid[:h.uid_len].decode("utf-8")
                except UnicodeDecodeError:
                    uid = None  # upb rejects it: the reference path says so
                op = None if uid is None else open_.get(uid)
                if op is not None:
                    ep = op.episode
                    stream = route[1]
                    seqs = ep.streams[stream]
                    seq = h.seq  # a Python int from here: it is stored
                    message = None  # decoded only for whole-message streams
                    if (
                        seq > seqs.max_seen
                        and ep.end_last_seq is None
                        and ep.station == route[0]
                        and ep.first_wall_ns is not None
                    ):
                        if route[6]:  # whole: decoded by upb, as the reference path does
                            try:
                                message = route[5](payload)
                            except DecodeError:  # upb rejects it: the reference path says so
                                self._flush_batch(done)
                                self._one_live(key, str(encoding), payload)
                                continue
                        writer = op.writer
                        try:
                            if message is not None:
                                writer.write(stream, payload, message, seq, h.wall)
                            else:  # ShardWriter.add: the record into the open data batch
                                batch = writer._data
                                if type(batch) is Batch:  # compiled (always, unless a test swaps it)
                                    (<Batch>batch).add_bytes(route[3], <uint32_t>h.seq, <uint64_t>h.wall, payload)
                                else:
                                    batch.add(route[3], <uint32_t>h.seq, <uint64_t>h.wall, payload)
                        except OSError as e:
                            self._flush_batch(done)
                            self._write_failed(op, e)
                            continue
                        if seq == seqs.below:  # no gap below it (else it waits above one: SeqSet.add)
                            seqs.below = seq + 1
                        else:
                            seqs.above.add(seq)
                        seqs.max_seen = seq
                        first_wall, last_wall = ep.first_wall_ns, ep.last_wall_ns
                        if h.wall > last_wall:
                            ep.last_wall_ns = h.wall
                        elif h.wall < first_wall:
                            ep.first_wall_ns = h.wall
                        first_mono, last_mono = ep.first_mono_ns, ep.last_mono_ns
                        if h.mono > last_mono:
                            ep.last_mono_ns = h.mono
                        elif h.mono < first_mono:
                            ep.first_mono_ns = h.mono
                        if walls is not None:
                            walls.append(h.wall)
                        acc = done.get(op)
                        if acc is None:
                            done[op] = [1, n]
                        else:
                            acc[0] += 1
                            acc[1] += n
                        continue
        self._flush_batch(done)
        self._one_live(key, str(encoding), payload)
    self._flush_batch(done)
