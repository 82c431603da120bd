"""The dashboard without Zenoh: message → archetype functions, the Recorder's checks and counters, read back
from a real .rrd recording; the arm chain against services/kinematics; settings and CLI errors."""

from __future__ import annotations

import collections
import math
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from m2r.v1 import events_pb2, ingest_pb2
from services.common import wire
from services.common.config import load_service_config
from services.common.errors import ConfigError, WireError
from services.common.keys import FleetKeys
from services.dashboard import arms, blueprint
from services.dashboard import log as L
from services.dashboard.recorder import Recorder
from services.dashboard.settings import DashboardSettings
from tests.conftest import REPO, m2r_command
from tests.dashboard.fleet import stream_message

WALL0_NS = 1_797_000_000_000_000_000
KEYS = FleetKeys("unit")


def key(station: str, stream: str) -> str:
    return KEYS.master_stream(station, stream)


def message(kind: str, station: str = "station-1", seq: int = 0, t_s: float = 0.0):
    return stream_message(kind, station, seq, t_s, WALL0_NS)


def read_back(path: Path) -> tuple[collections.Counter, dict[str, list]]:
    """Rows per entity, and every non-static chunk's record batch per entity, of an .rrd's recording."""
    rows: collections.Counter = collections.Counter()
    batches: dict[str, list] = collections.defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).store().stream():
        rows[chunk.entity_path] += chunk.num_rows
        if not chunk.is_static:
            batches[chunk.entity_path].append(chunk.to_record_batch())
    return rows, batches


@pytest.fixture
def recording(tmp_path: Path):
    """A Recorder writing to an .rrd file; call the returned `finish()` to close it and read it back."""
    path = tmp_path / "unit.rrd"
    rec = rr.RecordingStream("m2r-dashboard-test")
    rec.save(path)
    recorder = Recorder(rec, DashboardSettings(wrench_every=2), KEYS)

    def finish():
        recorder.flush()
        rec.flush()
        rec.disconnect()
        return read_back(path)

    return recorder, finish


def test_recorder_logs_every_stream_at_capture_time_and_counts_what_it_skips(recording) -> None:
    recorder, finish = recording
    for seq in range(10):
        t = seq * 0.01
        for kind, stream in (("Wrench", "wrench"), ("JointState", "joints"), ("Gaze", "gaze")):
            assert recorder.add(key("station-1", stream), wire.encode(message(kind, seq=seq, t_s=t)))
    no_fix = message("Gaze", seq=10, t_s=0.1)
    no_fix.valid = False
    recorder.add(key("station-1", "gaze"), wire.encode(no_fix))
    recorder.add(
        key("station-1", "stereo"),
        wire.encode(message("StereoFrame")),
        "application/protobuf;m2r.v1.StereoFrame",
    )
    start = stream_message_event("start")
    recorder.add(key("station-1", "events"), wire.encode(start))
    status = ingest_pb2.IngestStatus(
        ingest_id="i",
        stamp_wall_ns=WALL0_NS,
        stations=[ingest_pb2.StationCounters(station="station-1", messages_lost=3)],
    )
    assert recorder.add_ingest_status(wire.encode(status))

    # Bad input: each is skipped under its reason, and nothing raises.
    nan_joints = message("JointState", seq=11)
    nan_joints.left.encoder_rad[2] = math.nan
    wrong_station = message("Gaze", station="station-2")
    not_jpeg = message("StereoFrame", seq=1)
    not_jpeg.left.jpeg = b"GIF89a"
    no_time = message("Wrench", seq=12)
    no_time.header.capture_wall_ns = 0
    bad = {
        "undecodable": (key("station-1", "wrench"), b"\x0a\xff\xff\xff\xff", ""),
        "wrong_schema": (key("station-1", "gaze"), b"", "application/protobuf;m2r.v1.Wrench"),
        "station_mismatch": (key("station-1", "gaze"), wire.encode(wrong_station), ""),
        "wrong_stream": (key("station-1", "wrench"), wire.encode(message("Gaze")), ""),
        "bad_joints": (key("station-1", "joints"), wire.encode(nan_joints), ""),
        "not_jpeg": (key("station-1", "stereo"), wire.encode(not_jpeg), ""),
        "no_capture_time": (key("station-1", "wrench"), wire.encode(no_time), ""),
        "oversized": (key("station-1", "stereo"), b"\x00" * (5 << 20), ""),
        "unknown_key": ("m2r/unit/master/station-1/sonar", b"", ""),
    }
    for k, payload, encoding in bad.values():
        assert not recorder.add(k, payload, encoding)
    assert not recorder.add_ingest_status(b"\xff\xff")
    assert dict(recorder.counters.skipped) == {**dict.fromkeys(bad, 1), "ingest_status_undecodable": 1}
    assert recorder.states["station-1"].bad_payloads["not_jpeg"] == 1
    assert recorder.counters.logged["wrench"] == 5 and recorder.counters.logged["wrench_decimated"] == 5

    rows, batches = finish()
    root = "/stations/station-1"
    assert rows[f"{root}/ft/left/force"] == 5 + 1  # every 2nd of 10 samples, plus the static series names
    assert rows[f"{root}/joints/right"] == 10 + 1
    assert rows[f"{root}/stereo/left/gaze"] == 11
    assert rows[f"{root}/stereo/right/image"] == 1
    assert rows[f"{root}/world/left_arm/links"] >= 1
    assert rows[f"{root}/events"] == 1
    # The invalid gaze sample draws nothing; the valid ones one point in image pixels.
    gaze = [
        p for b in batches[f"{root}/stereo/left/gaze"] for p in b.column("Points2D:positions").to_pylist()
    ]
    assert [len(p) for p in gaze] == [1] * 10 + [0]
    assert gaze[0][0] == pytest.approx([188.0, 128.0], abs=1e-3)
    # Capture times from the header, on both timelines.
    force = batches[f"{root}/ft/left/force"][0]
    wall = force.column(L.TIMELINE_WALL).cast("int64").to_pylist()
    mono = force.column(L.TIMELINE_MONO).cast("int64").to_pylist()
    assert wall[0] == WALL0_NS and mono[:2] == [0, 20_000_000]
    # The station's status panel carries the ingest's loss counter and what the dashboard skipped.
    texts = [t for b in batches[f"{root}/status"] for t in b.column("TextDocument:text").to_pylist()]
    assert any("3 lost" in t[0] for t in texts) and any("not_jpeg 1" in t[0] for t in texts)


def stream_message_event(kind: str) -> events_pb2.EpisodeEvent:
    from tests.wire.samples import all_messages

    event = all_messages()[f"EpisodeEvent.{kind}"]
    event.header.capture_wall_ns = WALL0_NS
    return event


def test_stereo_items_keep_the_jpeg_bytes_and_refuse_what_is_not_a_jpeg() -> None:
    frame = message("StereoFrame")
    stamped = L.stereo_items(frame)
    assert [i.path for i in stamped.items] == [
        "stations/station-1/stereo/left/image",
        "stations/station-1/stereo/right/image",
    ]
    assert (stamped.wall_ns, stamped.mono_ns) == (frame.header.capture_wall_ns, frame.header.capture_mono_ns)
    blob = stamped.items[0].archetype.blob.as_arrow_array().to_pylist()[0]
    assert bytes(blob) == frame.left.jpeg  # not decoded, not re-encoded
    frame.right.jpeg = b"\x89PNG not a jpeg"
    with pytest.raises(WireError) as e:
        L.stereo_items(frame)
    assert e.value.reason == "not_jpeg"


def test_station_state_follows_the_episode_and_the_status_names_it() -> None:
    state = L.StationState()
    events = [stream_message_event(k) for k in ("start", "subtask")]
    lines = [state.apply(e) for e in events]
    assert lines[0].startswith("start 0f0f0f0f task bottle-cap bottle A seed 3")
    assert state.subtask == "GraspCap" and state.episodes_seen == 1
    text = L.status_item("station-1", state).archetype.text.as_arrow_array().to_pylist()[0]
    assert "**Subtask: GraspCap**" in text and "no status received" in text
    state.apply(stream_message_event("end"))
    assert state.subtask == "-" and state.last_outcome == "success"
    assert "abort" in state.apply(stream_message_event("abort")) and state.last_outcome.startswith("aborted")


def test_arm_chain_matches_services_kinematics() -> None:
    fk = pytest.importorskip("services.kinematics.fk")
    chain = arms.chain_function("ur5")
    rng = np.random.default_rng(0)
    for q in rng.uniform(-math.pi, math.pi, size=(20, 6)):
        points = chain(q)
        assert points.shape == (8, 3)
        assert np.allclose(points[0], 0.0)
        assert np.allclose(points[6], fk.fk_flange(q)[:3, 3])
        assert np.allclose(points[7], fk.fk_tip(q)[:3, 3])
        # The fallback (DH table only) draws the same chain.
        fallback = [f[:3, 3] for f in arms._dh_frames(q, arms.table("ur5"))]
        assert np.allclose(np.stack(fallback), points[:7])


def test_blueprint_has_a_tab_per_station_and_the_fleet() -> None:
    for stations in ([], ["station-1"], ["b", "a"]):
        bp = blueprint.build(stations)
        tabs = bp.root_container.contents
        assert [t.name for t in tabs] == [*sorted(stations), "fleet"]


def test_arm_bases_default_to_the_sim_layout_and_bad_settings_are_named(tmp_path: Path) -> None:
    layout = pytest.importorskip("services.sim.layout").Layout()
    assert arms.arm_bases() == {arm: (layout.base_xyz_m[arm], layout.base_yaw_rad) for arm in L.ARMS}
    assert arms.arm_bases([1, 2, 3], None, 0.5)["left"] == ((1, 2, 3), 0.5)
    assert DashboardSettings().bind == "127.0.0.1"
    for body, needle in (
        ("[dashboard]\nweb_prot = 1\n", "dashboard.web_prot"),
        ("[dashboard]\nleft_base_xyz_m = [1, 2]\n", "left_base_xyz_m"),
        ("[dashboard]\nsave = 'x.mcap'\n", ".rrd"),
        ("[dashboard]\nwrench_every = 0\n", "wrench_every"),
    ):
        path = tmp_path / "m2r.toml"
        path.write_text(body)
        with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
            load_service_config(path, "dashboard", DashboardSettings)


def test_cli_rejects_a_bad_port_and_a_taken_port() -> None:
    bad = subprocess.run(
        m2r_command("dashboard", "--web-port", "70000"), capture_output=True, text=True, cwd=REPO
    )
    assert bad.returncode == 2 and "web_port" in bad.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        busy = subprocess.run(
            m2r_command("dashboard", "--grpc-port", str(port), "--connect", "tcp/127.0.0.1:1"),
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=60,
        )
    assert busy.returncode == 1 and f"cannot serve the rerun gRPC server on 127.0.0.1:{port}" in busy.stderr
