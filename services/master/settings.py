"""Settings of `m2r master` (the `[master]` section): the station and the rates of its streams."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from services.common.config import limits
from services.common.errors import ConfigError
from services.common.keys import KeySpaceError, check_name
from services.master.rigs.hardware.settings import HardwareSettings


@dataclass
class StreamRates:
    """Nominal capture rate of each stream, Hz (rig defaults: encoders 100, F/T 500, gaze 120, stereo 10)."""

    joints: float = field(default=100.0, metadata=limits(min=1.0, max=2000.0))
    wrench: float = field(default=500.0, metadata=limits(min=1.0, max=5000.0))
    gaze: float = field(default=120.0, metadata=limits(min=1.0, max=1000.0))
    stereo: float = field(default=10.0, metadata=limits(min=0.5, max=120.0))

    def as_dict(self) -> dict[str, float]:
        """Stream name → rate, Hz (the Rig interface's `rates_hz`)."""
        return {"joints": self.joints, "wrench": self.wrench, "gaze": self.gaze, "stereo": self.stereo}


@dataclass
class SimRigSettings:
    """The simulated rig's scripted demonstrator (`[master.sim]`; services.sim.demonstrator.DemoConfig)."""

    # GraspBottle: how far short of the bottle's axis the right tip stops along its approach, [low, high]
    # m, drawn per episode; [0, 0]: on the axis every time. See DemoConfig.bottle_grasp_short_m.
    bottle_grasp_short_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        from services.sim.bottles import grasp_short_problem  # no simulator in it: no MuJoCo loaded

        problem = grasp_short_problem(self.bottle_grasp_short_m)
        if problem:
            raise ConfigError(f"master.sim.{problem}")

    def demo_config(self):  # -> DemoConfig; imported here, so only a simulated station loads MuJoCo
        from services.sim.demonstrator import DemoConfig

        return DemoConfig(bottle_grasp_short_m=tuple(self.bottle_grasp_short_m))


@dataclass
class MasterSettings:
    station: str = "station-1"
    rig: Literal["sim", "replay", "hardware"] = "sim"
    rates_hz: StreamRates = field(default_factory=StreamRates)
    # Path of the calibration artifact applied to FK(encoders); empty: publish uncalibrated poses.
    calibration: str = ""
    # Spool on disk for unacknowledged messages; recording stops loudly when it is full.
    spool_max_bytes: int = field(default=2 << 30, metadata=limits(min=1 << 10))
    # Until acknowledged, an episode's closing event is put again this often, s (docs/delivery.md).
    end_repeat_s: float = field(default=2.0, metadata=limits(min=0.05, max=60.0))
    # Simulated and replayed rigs: play their capture clock at this multiple of real time (0: flat out).
    pace: float = field(default=1.0, metadata=limits(min=0.0, max=100.0))
    # The hardware rig's devices (`[master.hardware]`, services/master/rigs/hardware/settings.py).
    hardware: HardwareSettings = field(default_factory=HardwareSettings)
    # The simulated rig's demonstrator (`[master.sim]`).
    sim: SimRigSettings = field(default_factory=SimRigSettings)

    def __post_init__(self) -> None:
        # The station is a key chunk and the name of its spool directory: ".." would be M2R_HOME itself.
        try:
            check_name("station", self.station)
        except KeySpaceError as e:
            raise ConfigError(f"master.station: {e}") from None
