"""Episode bookkeeping: seq sets, merged gap ranges, completeness, extent and loss."""

from __future__ import annotations

import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from m2r.v1 import events_pb2, header_pb2
from services.common import wire
from services.common.errors import WireError
from services.common.keys import STREAMS
from services.ingest.episode import TAIL_PROBE, Episode, RangeSet, SeqSet, merge_ranges, range_count

UID = "0f" * 16


@given(st.sets(st.integers(0, 300)), st.integers(0, 320))
def test_seqset_missing_ranges_are_the_merged_complement(seqs: set[int], last: int) -> None:
    s = SeqSet()
    order = list(seqs)
    random.Random(0).shuffle(order)
    for seq in order:
        assert s.add(seq)
        assert not s.add(seq)
    assert len(s) == len(seqs) and all(seq in s for seq in seqs)
    missing = s.missing(last)
    assert missing == merge_ranges([q for q in range(last + 1) if q not in seqs])
    assert range_count(missing) + s.count_upto(last) == last + 1
    assert s.max_seen == max(seqs, default=-1)


def test_seqset_memory_follows_the_out_of_order_seqs_only() -> None:
    s = SeqSet()
    for seq in range(10_000):
        s.add(seq)
    s.add(10**15)  # a bogus huge seq costs one entry
    assert s.below == 10_000 and s.above == {10**15}
    assert s.missing(10**15) == [(10_000, 10**15 - 1)]


def test_rangeset_counts_new_seqs_only() -> None:
    r = RangeSet()
    assert r.add(5, 9) == 5
    assert r.add(7, 12) == 3
    assert r.add(0, 3) == 4
    assert r.add(4, 4) == 1 and r.ranges == [(0, 12)]
    assert r.add(0, 12) == 0 and len(r) == 13


def event(seq: int, **kind) -> events_pb2.EpisodeEvent:
    h = header_pb2.Header(station="st", episode_uid=UID, stream=wire.STREAM_ENUM["events"], seq=seq,
                          capture_wall_ns=1000 + seq)  # fmt: skip
    return events_pb2.EpisodeEvent(header=h, **kind)


def end_event(seq: int, counts: dict[str, int]) -> events_pb2.EpisodeEvent:
    streams = [
        events_pb2.StreamCount(stream=wire.STREAM_ENUM[s], last_seq=max(n - 1, 0), count=n)
        for s, n in counts.items()
    ]
    return event(seq, end=events_pb2.EpisodeEnd(streams=streams, task_success=True))


def store(ep: Episode, stream: str, seq: int, message=None) -> bool:
    return ep.store(stream, seq, message, 1000 + seq, seq, 10)


def test_an_episode_is_complete_once_its_end_is_known_and_every_seq_is_stored() -> None:
    ep = Episode("st", UID, 0.0)
    store(ep, "events", 0, event(0, start=events_pb2.EpisodeStart(bottle="C", task="bottle-cap", seed=7)))
    for seq in (0, 1, 3):
        store(ep, "joints", seq)
    assert not ep.is_complete() and ep.resend_ranges("joints", 10) == [
        (2, 2)
    ]  # before the end: gaps in sight
    store(ep, "events", 2, end_event(2, {"joints": 5, "wrench": 0, "events": 3}))
    assert ep.ended == "end" and ep.bottle == "C" and ep.seed == 7
    assert ep.expected() == {"joints": 5, "wrench": 0, "gaze": 0, "stereo": 0, "events": 3}
    assert {s: ep.resend_ranges(s, 10) for s in STREAMS if ep.resend_ranges(s, 10)} == {
        "joints": [(2, 2), (4, 4)],
        "events": [(1, 1)],
    }
    assert ep.note_requested("joints", [(2, 2), (4, 4)]) == 2 and ep.note_requested("joints", [(2, 2)]) == 0
    with pytest.raises(WireError) as info:
        ep.check_extent("joints", 5)
    assert info.value.reason == "header_mismatch"
    store(ep, "joints", 2)
    store(ep, "joints", 4)
    assert not ep.is_complete()
    store(ep, "events", 1, event(1, subtask=events_pb2.SubtaskBoundary(subtask=2)))
    assert ep.is_complete() and ep.lost() == dict.fromkeys(STREAMS, 0)
    assert [s.subtask for s in ep.subtasks] == ["SUBTASK_GRASP_CAP"] and ep.gaps_requested() == 2


def test_an_aborted_episode_probes_its_spool_past_the_highest_seq() -> None:
    ep = Episode("st", UID, 0.0)
    for seq in (0, 2):
        store(ep, "wrench", seq)
    store(ep, "events", 4, event(4, abort=events_pb2.EpisodeAbort(reason="killed")))
    assert ep.ended == "abort" and ep.abort_reason == "killed"
    assert ep.resend_ranges("wrench", 10) == [(1, 1), (3, 2 + TAIL_PROBE)]
    assert ep.resend_ranges("gaze", 10) == [(0, TAIL_PROBE - 1)]
    assert ep.resend_ranges("events", 10) == [(0, 3)]
    assert ep.note_requested("wrench", ep.resend_ranges("wrench", 10)) == 1  # the probe is not a known gap
    assert ep.lost() == {"joints": 0, "wrench": 1, "gaze": 0, "stereo": 0, "events": 4}
    assert not ep.is_complete()
