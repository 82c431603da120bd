# Declarations the compiled batch loop (batch_compiled.pyx) cimports to add records without a Python call.
from libc.stdint cimport uint16_t, uint32_t, uint64_t


cdef class Records:
    cdef char *buf
    cdef Py_ssize_t size, capacity
    cdef uint16_t *channels  # per message, in record order
    cdef uint64_t *times
    cdef uint64_t *offsets
    cdef Py_ssize_t count, slots
    cdef int exports  # buffer views handed out: the memory must not move or be reused meanwhile
    cdef char *reserve(self, uint16_t channel, uint64_t log_time, Py_ssize_t n) except NULL


cdef class Batch:
    cdef Records records
    cdef readonly Py_ssize_t limit
    cdef public object on_full
    cdef char *_record(self, uint16_t channel, uint32_t sequence, uint64_t log_time, Py_ssize_t n) except NULL
    cdef int add_bytes(self, uint16_t channel, uint32_t sequence, uint64_t log_time, bytes data) except -1
