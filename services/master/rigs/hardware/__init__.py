"""The hardware rig: a real master station's devices, each read by its own thread, merged in capture order.

One module per source (encoders, force_torque, gaze_udp, stereo_uvc, pedal), the merge (merge), the rig
(rig) and its settings (settings). The devices' wire protocols are docs/hardware.md. `HardwareRig` is
imported on first use, so that the settings load without OpenCV or numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.master.rigs.hardware.rig import HardwareRig

__all__ = ["HardwareRig"]


def __getattr__(name: str):
    if name == "HardwareRig":
        from services.master.rigs.hardware.rig import HardwareRig

        return HardwareRig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
