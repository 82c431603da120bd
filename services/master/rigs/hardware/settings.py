"""Settings of the hardware rig (`[master.hardware]` and its sub-tables): devices, protocols, the pedal.

Stdlib and `limits` only, so loading a config file never imports OpenCV or numpy. The wire protocols the
devices speak are docs/hardware.md. An example:

    [master.hardware]
    bottle = "B"
    [master.hardware.encoders]
    port = "/dev/serial/by-id/usb-m2r_encoder-board-if00"
    [master.hardware.force_torque]
    ports = ["/dev/serial/by-id/usb-m2r_ft-left-if00", "/dev/serial/by-id/usb-m2r_ft-right-if00"]
    [master.hardware.camera]
    device = "/dev/video0"
    [master.hardware.pedal]
    device = "/dev/input/by-id/usb-PCsensor_FootSwitch-event-kbd"
"""

from __future__ import annotations

from dataclasses import dataclass, field

from services.common.config import limits
from services.common.errors import ConfigError
from services.master.rigs.hardware.keycodes import key_code

# Serial rates termios can set on Linux (8N1 framing: 10 bits on the wire per byte).
BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 2000000, 3000000)
WHERE = "master.hardware"


@dataclass
class EncoderSettings:
    """The encoder/gripper board of both master arms: one serial port, ASCII lines (docs/hardware.md)."""

    enabled: bool = True
    port: str = "/dev/ttyACM0"
    # 2 lines of ~85 B per 100 Hz tick need ≥ 170 kbit/s; USB CDC boards ignore the rate.
    baud: int = field(default=921600, metadata=limits(choices=BAUD_RATES))


@dataclass
class ForceTorqueSettings:
    """The fingertip F/T sensors: one serial port each, 32-byte binary frames (docs/hardware.md)."""

    enabled: bool = True
    ports: list[str] = field(default_factory=lambda: ["/dev/ttyUSB0", "/dev/ttyUSB1"])
    baud: int = field(default=921600, metadata=limits(choices=BAUD_RATES))
    # Scale of the frame's int32 counts: force_n = counts / counts_per_n, torque_nm = counts / counts_per_nm.
    counts_per_n: float = field(default=1_000_000.0, metadata=limits(min=1e-9))
    counts_per_nm: float = field(default=1_000_000.0, metadata=limits(min=1e-9))

    def __post_init__(self) -> None:
        if not self.ports or len(self.ports) > 2:
            raise ConfigError(f"{WHERE}.force_torque.ports: give one or two serial ports, got {self.ports!r}")


@dataclass
class GazeSettings:
    """The HMD eye tracker's UDP datagrams (docs/hardware.md). Bind to loopback unless the HMD is remote."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = field(default=7461, metadata=limits(min=0, max=65535))  # 0: any free port (tests)


@dataclass
class CameraSettings:
    """The stereo UVC camera (a ZED Mini: one side-by-side frame, left eye first) and the global views."""

    enabled: bool = True
    device: str = "0"  # a V4L2 index ("0") or a path ("/dev/video0")
    # The side-by-side frame the camera delivers (both eyes), and its frame rate; the stereo stream is
    # decimated from it to [master.rates_hz] stereo.
    width_px: int = field(default=2560, metadata=limits(min=2, max=16384))
    height_px: int = field(default=720, metadata=limits(min=1, max=8192))
    fps: float = field(default=30.0, metadata=limits(min=1.0, max=240.0))
    # Transmit each eye's whole frame instead of the global-view crop (gaze then stays in frame pixels).
    full_frames: bool = False
    global_view_px: int = field(default=256, metadata=limits(min=16, max=4096))
    # Centres of the global-view crops in each eye's frame, px (the paper: [678, 428] and [756, 428]).
    left_crop_centre_px: tuple[float, float] = (678.0, 428.0)
    right_crop_centre_px: tuple[float, float] = (756.0, 428.0)
    # Pinhole intrinsics (fx, fy, cx, cy) of each eye's whole frame, px; the crops' follow from them.
    # Default: the ideal 90° camera of the simulator. Put the camera's own calibration here.
    left_intrinsics_px: tuple[float, float, float, float] = (640.0, 640.0, 640.0, 360.0)
    right_intrinsics_px: tuple[float, float, float, float] = (640.0, 640.0, 640.0, 360.0)

    @property
    def eye_size_px(self) -> tuple[int, int]:
        return self.width_px // 2, self.height_px

    def crop_origin_px(self, eye: str) -> tuple[int, int]:
        """Top-left corner of the eye's global view in its frame, px."""
        cx, cy = self.left_crop_centre_px if eye == "left" else self.right_crop_centre_px
        half = self.global_view_px / 2
        return int(cx - half), int(cy - half)

    def __post_init__(self) -> None:
        if self.width_px % 2:
            raise ConfigError(
                f"{WHERE}.camera.width_px = {self.width_px}: a side-by-side frame has an even width"
            )
        w, h = self.eye_size_px
        for eye in ("left", "right"):
            centre = getattr(self, f"{eye}_crop_centre_px")
            intrinsics = getattr(self, f"{eye}_intrinsics_px")
            key = f"{WHERE}.camera.{eye}_crop_centre_px"
            if len(centre) != 2:
                raise ConfigError(f"{key} = {list(centre)}: expected [x, y]")
            if len(intrinsics) != 4:
                raise ConfigError(
                    f"{WHERE}.camera.{eye}_intrinsics_px = {list(intrinsics)}: expected [fx, fy, cx, cy]"
                )
            half = self.global_view_px / 2
            x0, y0 = centre[0] - half, centre[1] - half
            if x0 != int(x0) or y0 != int(y0):
                raise ConfigError(f"{key} = {list(centre)}: the crop's corner must fall on a whole pixel")
            if x0 < 0 or y0 < 0 or x0 + self.global_view_px > w or y0 + self.global_view_px > h:
                raise ConfigError(
                    f"{key} = {list(centre)}: a {self.global_view_px}² crop there leaves the {w}×{h} eye"
                )


@dataclass
class PedalSettings:
    """The foot pedal, an evdev keyboard. Keys by name (KEY_A) or code; one key may serve several roles."""

    device: str = "/dev/input/by-id/usb-PCsensor_FootSwitch-event-kbd"
    start_key: str = "KEY_A"  # idle: start an episode (GraspBottle begins)
    next_key: str = "KEY_B"  # recording: the next subtask begins (GraspCap, then Rotate)
    end_key: str = "KEY_C"  # recording: end the episode, the demonstration succeeded
    fail_key: str = ""  # recording: end the episode, the demonstration failed ("": no such key)
    # Take the device exclusively (EVIOCGRAB) so the pedal does not also type into the desktop.
    grab: bool = True
    # A second press of the same key within this time is a bounce, ignored, s.
    debounce_s: float = field(default=0.2, metadata=limits(min=0.0, max=5.0))

    def __post_init__(self) -> None:
        for role in ("start_key", "next_key", "end_key", "fail_key"):
            name = getattr(self, role)
            if role == "fail_key" and name == "":
                continue
            try:
                key_code(name)
            except ValueError as e:
                raise ConfigError(f"{WHERE}.pedal.{role}: {e}") from None
        if self.fail_key and key_code(self.fail_key) == key_code(self.end_key):
            raise ConfigError(f"{WHERE}.pedal.fail_key: must differ from end_key ({self.end_key})")

    def codes(self) -> dict[str, int | None]:
        fail = key_code(self.fail_key) if self.fail_key else None
        return {
            "start": key_code(self.start_key),
            "next": key_code(self.next_key),
            "end": key_code(self.end_key),
            "fail": fail,
        }


@dataclass
class HardwareSettings:
    # The labels of the episodes this station records (the bottle on its table).
    task: str = "bottle-cap"
    bottle: str = "A"
    encoders: EncoderSettings = field(default_factory=EncoderSettings)
    force_torque: ForceTorqueSettings = field(default_factory=ForceTorqueSettings)
    gaze: GazeSettings = field(default_factory=GazeSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    pedal: PedalSettings = field(default_factory=PedalSettings)
    # Samples are held this long before they leave in capture order, so that sources read by different
    # threads interleave correctly; a sample later than this is still delivered, counted as late, s.
    merge_window_s: float = field(default=0.1, metadata=limits(min=0.001, max=2.0))
    # A device that fails or vanishes is reopened this often until it is back, s.
    reopen_s: float = field(default=1.0, metadata=limits(min=0.05, max=60.0))
    # A device that sends nothing valid for this long is reported (once per outage), s.
    silence_s: float = field(default=1.0, metadata=limits(min=0.05, max=60.0))
    # Samples waiting for the agent at most; beyond, new samples are dropped and counted (loudly).
    queue_max: int = field(default=50_000, metadata=limits(min=100, max=10_000_000))
