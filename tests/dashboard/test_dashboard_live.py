"""`m2r dashboard` as a process against a real router and a fake fleet: --save to .rrd, and the web viewer
opened in headless Chromium (screenshot not blank, the stereo frames and gaze marker on screen)."""

from __future__ import annotations

import collections
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr

from services.dashboard import log as L
from tests.conftest import REPO, free_port, m2r_command, wait_until
from tests.dashboard.chromium import Chromium, find_chromium
from tests.dashboard.fleet import EYE_RGB, FakeFleet

STATIONS = ["station-1", "station-2"]
# The browser test streams one station, slowly: the viewer draws in software on the CPU, and on a loaded
# machine it fell minutes behind two stations at these rates with the wrench at 25 Hz.
BROWSER_STATIONS = ["station-1"]
BROWSER_RATES_HZ = {"joints": 10.0, "wrench": 10.0, "gaze": 10.0, "stereo": 2.0}
FLEET = "dash"
# Set to a path (e.g. docs/img/dashboard.png) to keep the browser test's screenshot there.
SCREENSHOT_ENV = "M2R_DASHBOARD_SCREENSHOT"
TOP_BAR_PX = 40


class DashboardProcess:
    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            m2r_command("dashboard", "--fleet", FLEET, *args),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=REPO,
        )
        self.lines: list[str] = []

    def read_until(self, marker: str) -> str:
        for line in self.proc.stdout:
            self.lines.append(line)
            if marker in line:
                return line
        raise AssertionError(f"dashboard exited before {marker!r}: {''.join(self.lines)}")

    def stop(self, sig: signal.Signals = signal.SIGTERM) -> tuple[int, str]:
        self.proc.send_signal(sig)
        try:
            out, _ = self.proc.communicate(timeout=30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.communicate()
        return self.proc.returncode, "".join(self.lines) + out


def listening_tcp() -> set[tuple[str, int]]:
    """(address, port) of every listening IPv4 TCP socket on this host, from /proc/net/tcp."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        if state == "0A":  # LISTEN
            address_hex, port_hex = local.split(":")
            address = ".".join(str(b) for b in reversed(bytes.fromhex(address_hex)))
            out.add((address, int(port_hex, 16)))
    return out


def rows_by_entity(path: Path) -> tuple[collections.Counter, dict[str, object]]:
    """Rows per entity of the recording in an .rrd, and the first non-static chunk of each entity."""
    rows: collections.Counter = collections.Counter()
    first: dict[str, object] = {}
    for chunk in rr.chunk.RrdReader(path).store().stream():
        rows[chunk.entity_path] += chunk.num_rows
        if not chunk.is_static:
            first.setdefault(chunk.entity_path, chunk)
    return rows, first


def test_save_records_every_station_and_skips_bad_payloads(router, tmp_path: Path) -> None:
    out = tmp_path / "fleet.rrd"
    dash = DashboardProcess("--connect", router.endpoint, "--save", str(out))
    dash.read_until("recording to")
    with FakeFleet(router.endpoint, FLEET, STATIONS) as fleet:
        assert wait_until(lambda: fleet.published["stereo"] >= 20, timeout_s=20)
        fleet.put_raw("station-1", "wrench", b"\x0a\xff\xff\xff not protobuf")  # undecodable
        fleet.put_raw("station-1", "gaze", b"", schema="m2r.v1.Wrench")  # wrong schema
        # good traffic goes on; 24 frames a station published, so that a frame still in flight when the
        # dashboard stops does not fail the check of 20 recorded below
        assert wait_until(lambda: fleet.published["stereo"] >= 48, timeout_s=20)
    rc, text = dash.stop(signal.SIGTERM)
    assert rc == 0, text
    assert "undecodable 1" in text and "wrong_schema 1" in text, text
    assert "dropped (queue full) 0" in text, text

    rows, first = rows_by_entity(out)
    for station in STATIONS:
        root = f"/stations/{station}"
        for eye in L.EYES:
            assert rows[f"{root}/stereo/{eye}/image"] >= 20, rows
            assert rows[f"{root}/stereo/{eye}/gaze"] >= 60, rows
        for arm in L.ARMS:
            for quantity in ("force", "torque"):
                assert rows[f"{root}/ft/{arm}/{quantity}"] >= 150, rows
            assert rows[f"{root}/joints/{arm}"] >= 50, rows
            assert rows[f"{root}/world/{arm}_arm/links"] >= 20, rows
        assert rows[f"{root}/events"] >= 2 and rows[f"{root}/status"] >= 2, rows
        assert rows[f"{root}/ingest/episodes"] >= 2, rows

    # Images are the JPEG bytes that came over the wire, not decoded pixels.
    image = first["/stations/station-1/stereo/left/image"].to_record_batch()
    blob = bytes(image.column("EncodedImage:blob")[0].as_py()[0])
    assert blob.startswith(b"\xff\xd8") and blob.endswith(b"\xff\xd9")
    assert image.column("EncodedImage:media_type")[0].as_py() == ["image/jpeg"]
    # F/T: six channels per arm, stamped with the header's capture times (both timelines).
    force = first["/stations/station-1/ft/left/force"]
    assert set(force.timeline_names) == {L.TIMELINE_WALL, L.TIMELINE_MONO}
    assert len(force.to_record_batch().column("Scalars:scalars")[0].as_py()) == 3
    # Arm strips: base, six DH frames (the last is the flange), tip.
    links = first["/stations/station-2/world/right_arm/links"].to_record_batch()
    assert len(links.column("LineStrips3D:strips")[0].as_py()[0]) == 8


def _colour_pixels(image_bgr: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 40) -> int:
    """Pixels within `tolerance` of `rgb` on every channel."""
    target = np.array(rgb[::-1], dtype=np.int16)
    return int((np.abs(image_bgr.astype(np.int16) - target).max(axis=-1) <= tolerance).sum())


def _hue_pixels(image_bgr: np.ndarray, eye: str, margin: int = 25) -> int:
    """Pixels of the eye's hue however faded (the viewer dims an image while the next one decodes)."""
    b, g, r = (image_bgr[..., i].astype(np.int16) for i in range(3))
    if eye == "left":  # magenta: red and blue well above green
        return int(((r - g > margin) & (b - g > margin)).sum())
    return int(((g - r > margin) & (b - r > margin)).sum())  # cyan


def _decode(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


@pytest.mark.slow  # ~40 s: make test-slow
@pytest.mark.skipif(
    find_chromium() is None, reason="chromium is not installed (Debian: apt-get install chromium)"
)
def test_web_viewer_in_headless_chromium_shows_stereo_gaze_and_plots(router, tmp_path: Path) -> None:
    grpc_port, web_port = free_port(), free_port()
    dash = DashboardProcess(
        "--connect", router.endpoint, "--grpc-port", str(grpc_port), "--web-port", str(web_port)
    )
    line = dash.read_until("open the viewer at")
    url = re.search(r"(http://\S+)", line).group(1)
    assert url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}")
    listening = listening_tcp()
    for port in (grpc_port, web_port):  # loopback only, by default
        assert ("127.0.0.1", port) in listening and ("0.0.0.0", port) not in listening, listening

    browser = None
    shots: list[bytes] = []
    live = settled = False
    try:
        # The viewer loads its wasm before data flows. It renders on the CPU here (SwiftShader) and falls
        # behind real rates on a shared 2-core machine, so the fleet publishes slowly in this test.
        browser = Chromium(
            find_chromium(), tmp_path / "chromium", width=1600, height=1000, log_path=tmp_path / "chrome.log"
        )
        browser.open(url)

        def screenshot() -> np.ndarray:
            shots.append(browser.screenshot_png())
            return _decode(shots[-1])

        def full_colour(image: np.ndarray) -> bool:
            return all(_colour_pixels(image, rgb) > 20_000 for rgb in EYE_RGB.values())

        with FakeFleet(router.endpoint, FLEET, BROWSER_STATIONS, rates_hz=BROWSER_RATES_HZ) as fleet:
            # At least 8 s of data, so the plots hold some history. Headless Chromium rasterises in software
            # and, on a loaded machine, draws the stream far behind real time (seen: 100 s behind after
            # 110 s with both cores taken), so the stream stops after 20 s whether or not the frames have
            # shown yet: more data would only lengthen the wait below.
            started = time.monotonic()
            while time.monotonic() - started < 60 and (
                fleet.published["stereo"] < 16 or not (live or time.monotonic() - started > 20)
            ):
                # A frame is dimmed while the next one decodes: its hue shows either way.
                image = screenshot()
                live = live or all(_hue_pixels(image, eye) > 20_000 for eye in EYE_RGB)
                time.sleep(1.0)
            # The fleet goes quiet (sessions up, nothing published) and the viewer, which lags on the CPU,
            # shows frames at full colour once it has drawn what came.
            fleet.pause()
            assert fleet.published["stereo"] >= 16, f"the fake fleet published {fleet.published}"
            settled = wait_until(lambda: full_colour(screenshot()), timeout_s=120, interval_s=1.0)
            if settled and os.environ.get(SCREENSHOT_ENV):
                # For the README: wait until the viewer has caught up (the same picture twice below the
                # top bar, whose latency readout ticks on), so the plots show the whole run.
                previous = _decode(shots[-1])

                def caught_up() -> bool:
                    nonlocal previous
                    image = screenshot()
                    same = np.array_equal(image[TOP_BAR_PX:], previous[TOP_BAR_PX:])
                    previous = image
                    return same and full_colour(image)

                wait_until(caught_up, timeout_s=180, interval_s=2.0)
    finally:
        if browser is not None:
            browser.close()
        rc, text = dash.stop(signal.SIGINT)
    assert shots, "no screenshot taken"
    for i, shot in enumerate(shots[-3:]):  # for a failure's post-mortem
        (tmp_path / f"last-{i}.png").write_bytes(shot)
    png = shots[-1]
    (tmp_path / "dashboard.png").write_bytes(png)
    if os.environ.get(SCREENSHOT_ENV):
        Path(os.environ[SCREENSHOT_ENV]).write_bytes(png)
    assert rc == 0, text
    assert ("127.0.0.1", web_port) not in listening_tcp(), "the web viewer outlived the dashboard"
    image = _decode(png)
    assert image.shape[0] >= 800 and image.shape[1] >= 1500, image.shape
    assert float(image.std()) > 20.0, "the screenshot is blank"
    # Whether the frames showed while the fleet still streamed depends on the machine's load (the viewer
    # lags), so the check is that the streamed frames are on screen once it has drawn them.
    assert settled, (
        f"stereo colours not on screen (shown while streaming: {live}): "
        f"{[_colour_pixels(image, c) for c in EYE_RGB.values()]} pixels of each eye's colour"
    )
    assert _colour_pixels(image, L.GAZE_COLOUR, tolerance=30) > 30, "gaze marker not drawn"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 500, "too few colours for images + plots"
