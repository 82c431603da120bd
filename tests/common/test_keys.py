"""The key space: one builder for every key, names checked, demo keys parsed back."""

from __future__ import annotations

import pytest

from services.common.keys import FleetKeys, KeySpaceError


def test_keys_follow_the_documented_layout() -> None:
    k = FleetKeys("lab")
    assert k.master_stream("station-1", "wrench") == "m2r/lab/master/station-1/wrench"
    assert k.spool("station-1", "ab12", "gaze") == "m2r/lab/master/station-1/spool/ab12/gaze"
    assert k.spool_queryable("station-1") == "m2r/lab/master/station-1/spool/**"
    assert k.ack("station-1") == "m2r/lab/ingest/ack/station-1"
    assert k.model_announce("bottle-cap") == "m2r/lab/models/bottle-cap/announce"
    assert (
        k.model_file("bottle-cap", "v0001", "gaze.safetensors")
        == "m2r/lab/models/bottle-cap/v0001/gaze.safetensors"
    )
    assert k.model_files("bottle-cap") == "m2r/lab/models/bottle-cap/*/**"
    assert k.robot_status("twin-1") == "m2r/lab/robot/twin-1/status"
    assert k.alive("master", "station-1") == "m2r/lab/alive/master/station-1"


def test_demo_keys_parse_back_and_others_do_not() -> None:
    k = FleetKeys("lab")
    assert k.parse_master_stream(k.master_stream("s2", "stereo")) == ("s2", "stereo")
    for bad in ("m2r/lab/master/s2/spool/ab/gaze", "m2r/other/master/s2/gaze", "m2r/lab/master/s2/audio"):
        with pytest.raises(KeySpaceError):
            k.parse_master_stream(bad)


@pytest.mark.parametrize("name", ["", "a/b", "st*", "**", "$x", "a?b", "-lead", "x" * 65])
def test_names_that_are_not_one_plain_chunk_are_refused(name: str) -> None:
    with pytest.raises(KeySpaceError, match="station"):
        FleetKeys("lab").master_stream(name, "joints")


def test_unknown_streams_and_roles_are_refused() -> None:
    with pytest.raises(KeySpaceError, match="stream"):
        FleetKeys().master_stream("s1", "audio")
    with pytest.raises(KeySpaceError, match="role"):
        FleetKeys().alive("janitor", "x")
