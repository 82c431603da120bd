"""Capture stamps: messages read together keep their order; counted samples lose the reader's delay."""

from __future__ import annotations

import numpy as np

from services.master.rigs.hardware.source import ArrivalStamper, CounterClock

MS = 1_000_000


def test_messages_of_one_read_are_back_dated_by_their_wire_time() -> None:
    stamper = ArrivalStamper(baud=1_000_000)  # 10 µs a byte
    read_ns = 10_000 * MS
    assert stamper.stamp(read_ns, 5, bytes_after=64) == (read_ns - 640_000, 5 - 640_000)
    assert stamper.stamp(read_ns, 5, bytes_after=0) == (read_ns, 5)
    # A pseudo-terminal (or USB) delivers faster than the baud rate: stamps still strictly increase.
    assert stamper.stamp(read_ns, 5, bytes_after=32)[0] == read_ns + 1


def test_counted_samples_are_stamped_on_the_devices_clock_without_the_readers_delay() -> None:
    rng = np.random.default_rng(0)
    clock = CounterClock(rate_hz=500.0, modulo=1 << 16)
    t0 = 5_000 * MS
    true = [t0 + k * 2 * MS for k in range(2000)]
    delays = rng.integers(0, 6 * MS, len(true))  # the GIL, the scheduler, the USB adapter
    delays[::50] = 0  # now and then a frame is read at once
    counters = [(40_000 + k) % (1 << 16) for k in range(len(true))]  # it wraps at 65536
    stamps = [clock.stamp(c, t + d, t + d + 17)[0] for c, t, d in zip(counters, true, delays, strict=True)]
    arrivals = [t + d for t, d in zip(true, delays, strict=True)]
    assert all(s <= a for s, a in zip(stamps, arrivals, strict=True))  # never after the bytes arrived
    error_ms = (np.array(stamps[100:]) - np.array(true[100:])) / MS
    assert np.abs(error_ms).max() < 0.01  # vs up to 6 ms for the arrival times
    assert np.all(np.diff(stamps) > 0)


def test_one_counter_value_has_one_stamp_and_a_counter_going_back_restarts() -> None:
    clock = CounterClock(rate_hz=100.0, modulo=1 << 16)
    t = 1_000 * MS
    left = clock.stamp(7, t, 3)
    assert clock.stamp(7, t + MS, 4) == left  # the other arm's line of the same tick
    assert clock.stamp(8, t + 12 * MS, 5)[0] == t + 10 * MS  # tick 7's arrival set the clock
    restarted = clock.stamp(0, t + 15 * MS, 6)  # the board rebooted
    assert restarted[0] == t + 15 * MS


def test_a_device_slower_than_its_nominal_rate_is_held_near_its_arrivals() -> None:
    clock = CounterClock(rate_hz=1000.0, modulo=1 << 16, max_lag_s=0.02)  # it really runs at 100 Hz
    stamps = [clock.stamp(k, 1_000 * MS + k * 10 * MS, 0)[0] for k in range(30)]
    arrivals = [1_000 * MS + k * 10 * MS for k in range(30)]
    assert all(0 <= a - s <= 20 * MS for s, a in zip(stamps, arrivals, strict=True))


def test_a_device_off_its_nominal_rate_is_reported_and_stamped_at_arrival() -> None:
    reported = []
    clock = CounterClock(rate_hz=500.0, modulo=1 << 16, check_s=1.0, on_wrong_rate=reported.append)
    t0 = 1_000 * MS
    for k in range(1000):  # it really samples at 400 Hz
        arrival = t0 + k * 2_500_000
        stamp = clock.stamp(k % (1 << 16), arrival, arrival)[0]
    assert len(reported) == 1 and abs(reported[0] - 400.0) < 1.0
    assert stamp == arrival
