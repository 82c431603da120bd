"""A fake UR controller pair and fake ur_rtde interfaces that talk to it, as the real ones talk to a UR.

    cell = FakeURCell()                       # in the test process: both "controllers", threads
    robot = UR5Robot(..., rtde_factory=cell.factory(), peripherals=FakePeripherals())
    ...
    cell.arm("ur-left")                        # what the controller saw: calls, watchdog, stop cause

The servo process (another process) builds FakeRTDEControl/FakeRTDEReceive through the picklable
factory; they send each call as a JSON line over a Unix socket (multiprocessing.connection, bytes only,
no pickle) to the cell, which keeps each arm's state: joints tracking servoJ targets with a 20 ms lag,
the RTDE watchdog (armed by setWatchdog, it stops the script when no kick arrives for 1/min_hz s, as a UR
does), servo mode (servoStop), the script (stopScript), protective and emergency stops the test triggers.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from multiprocessing.connection import Client, Connection, Listener
from pathlib import Path

import numpy as np

from services.robot.peripherals import PeripheralReading
from services.robot.robot import ARMS, WrenchRing
from services.robot.ur5 import HOME_Q_RAD

AUTHKEY = b"m2r-fake-rtde"
HOSTS = {"left": "ur-left", "right": "ur-right"}
LAG_S = 0.02


@dataclass
class FakeArm:
    host: str
    q: np.ndarray
    target: np.ndarray
    script_running: bool = True
    servo_active: bool = False
    watchdog_hz: float = 0.0  # 0: not armed
    last_kick_s: float = 0.0
    protective: bool = False
    estop: bool = False
    connected_control: int = 0
    connected_receive: int = 0
    stop_cause: str = ""  # "servoStop", "stopScript", "watchdog", "" (still running)
    calls: Counter = field(default_factory=Counter)

    def stopped(self) -> bool:
        """The arm moves no more: servo mode left, or the script stopped (by the client or the watchdog)."""
        return not self.servo_active or not self.script_running


class FakeURCell:
    def __init__(self, q0: dict[str, tuple] | None = None, *, physics_hz: float = 500.0) -> None:
        q0 = q0 or {arm: np.asarray(HOME_Q_RAD[arm]) + 0.05 for arm in ARMS}
        self.arms = {
            HOSTS[arm]: FakeArm(HOSTS[arm], np.array(q0[arm], float), np.array(q0[arm], float))
            for arm in ARMS
        }
        self._lock = threading.Lock()
        self._dir = tempfile.mkdtemp(prefix="m2r-fake-rtde-")
        self.address = str(Path(self._dir) / "rtde.sock")
        self._listener = Listener(self.address, family="AF_UNIX", authkey=AUTHKEY)
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._accept, name="fake-ur-accept", daemon=True),
            threading.Thread(target=self._physics, args=(physics_hz,), name="fake-ur-physics", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def factory(self) -> FakeRTDEFactory:
        return FakeRTDEFactory(self.address)

    # -- what a test does -------------------------------------------------------------------------------
    def arm(self, host: str) -> FakeArm:
        """A snapshot of one arm's controller."""
        with self._lock:
            a = self.arms[host]
            return FakeArm(
                **{**a.__dict__, "q": a.q.copy(), "target": a.target.copy(), "calls": Counter(a.calls)}
            )

    def trigger_protective_stop(self, host: str, on: bool = True) -> None:
        with self._lock:
            self.arms[host].protective = on

    def close(self) -> None:
        self._stop.set()
        self._listener.close()
        with contextlib.suppress(FileNotFoundError):
            Path(self.address).unlink()
        shutil.rmtree(self._dir, ignore_errors=True)  # the socket's private directory

    # -- the controllers --------------------------------------------------------------------------------
    def _physics(self, hz: float) -> None:
        dt = 1.0 / hz
        while not self._stop.wait(dt):
            now = time.monotonic()
            with self._lock:
                for a in self.arms.values():
                    if a.watchdog_hz and a.script_running and now - a.last_kick_s > 1.0 / a.watchdog_hz:
                        a.script_running = False
                        a.servo_active = False
                        a.stop_cause = a.stop_cause or "watchdog"
                    if a.servo_active and a.script_running and not (a.protective or a.estop):
                        a.q = a.q + (a.target - a.q) * min(1.0, dt / LAG_S)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), name="fake-ur-conn", daemon=True).start()

    def _serve(self, conn: Connection) -> None:
        kind = host = None
        try:
            while True:
                request = json.loads(conn.recv_bytes())
                method, args = request["method"], request["args"]
                if method == "__open__":
                    kind, host = args
                    if host not in self.arms:
                        conn.send_bytes(json.dumps({"error": f"cannot connect to {host}"}).encode())
                        continue
                    with self._lock:
                        setattr(
                            self.arms[host],
                            f"connected_{kind}",
                            getattr(self.arms[host], f"connected_{kind}") + 1,
                        )
                    conn.send_bytes(json.dumps({"result": True}).encode())
                    continue
                result = self._call(kind, host, method, args)
                conn.send_bytes(json.dumps({"result": result}).encode())
        except (EOFError, OSError):
            pass
        finally:
            if host in self.arms:
                with self._lock:
                    a = self.arms[host]
                    setattr(a, f"connected_{kind}", max(0, getattr(a, f"connected_{kind}") - 1))
            conn.close()

    def _call(self, kind: str, host: str, method: str, args: list):
        with self._lock:
            a = self.arms[host]
            a.calls[method] += 1
            now = time.monotonic()
            if kind == "receive":
                return {
                    "getActualQ": lambda: a.q.tolist(),
                    "isProtectiveStopped": lambda: a.protective,
                    "isEmergencyStopped": lambda: a.estop,
                    "getSafetyMode": lambda: 3 if a.protective else 1,
                    "isConnected": lambda: True,
                    "disconnect": lambda: None,
                }[method]()
            if method == "setWatchdog":
                a.watchdog_hz, a.last_kick_s = float(args[0]), now
                return True
            if method == "kickWatchdog":
                a.last_kick_s = now
                return a.script_running
            if method == "servoJ":
                if not a.script_running or a.protective or a.estop:
                    return False
                a.servo_active = True
                a.stop_cause = ""
                a.target = np.asarray(args[0], float)
                return True
            if method == "servoStop":
                a.servo_active = False
                a.stop_cause = a.stop_cause or "servoStop"
                return True
            if method == "stopScript":
                a.script_running = False
                a.stop_cause = a.stop_cause or "stopScript"
                return None
            if method in ("disconnect", "isConnected", "isProgramRunning"):
                return a.script_running if method == "isProgramRunning" else True
            raise ValueError(f"the fake controller has no {method}")


class _Interface:
    kind = ""

    def __init__(self, address: str, host: str) -> None:
        try:
            self._conn = Client(address, family="AF_UNIX", authkey=AUTHKEY)
        except OSError as e:
            raise RuntimeError(f"ur_rtde: cannot connect to {host}: {e}") from None
        self._host = host
        self._call("__open__", self.kind, host)

    def _call(self, method: str, *args):
        self._conn.send_bytes(json.dumps({"method": method, "args": list(args)}).encode())
        reply = json.loads(self._conn.recv_bytes())
        if "error" in reply:
            raise RuntimeError(reply["error"])
        return reply["result"]


class FakeRTDEControl(_Interface):
    kind = "control"

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        return self._call("setWatchdog", min_frequency)

    def kickWatchdog(self) -> bool:
        return self._call("kickWatchdog")

    def servoJ(self, q, speed, acceleration, t, lookahead_time, gain) -> bool:
        return self._call("servoJ", list(q), speed, acceleration, t, lookahead_time, gain)

    def servoStop(self, a: float = 10.0) -> bool:
        return self._call("servoStop", a)

    def stopScript(self) -> None:
        self._call("stopScript")

    def isProgramRunning(self) -> bool:
        return self._call("isProgramRunning")

    def disconnect(self) -> None:
        self._call("disconnect")
        self._conn.close()


class FakeRTDEReceive(_Interface):
    kind = "receive"

    def getActualQ(self) -> list[float]:
        return self._call("getActualQ")

    def isProtectiveStopped(self) -> bool:
        return self._call("isProtectiveStopped")

    def isEmergencyStopped(self) -> bool:
        return self._call("isEmergencyStopped")

    def getSafetyMode(self) -> int:
        return self._call("getSafetyMode")

    def disconnect(self) -> None:
        self._call("disconnect")
        self._conn.close()


@dataclass(frozen=True)
class FakeRTDEFactory:
    """Picklable: the servo process rebuilds it and connects to the cell at `address`."""

    address: str

    def control(self, host: str) -> FakeRTDEControl:
        return FakeRTDEControl(self.address, host)

    def receive(self, host: str) -> FakeRTDEReceive:
        return FakeRTDEReceive(self.address, host)


class FakePeripherals:
    """Grippers that reach their command, quiet F/T sensors, a camera that shows a grey gradient."""

    def __init__(self, window: int = 64) -> None:
        self.opened = self.closed = False
        self.commands: list[dict[str, float]] = []
        self._gap = dict.fromkeys(ARMS, 0.085)
        self._ring = WrenchRing(window)
        self._ring.fill(np.zeros(12), time.monotonic_ns())
        self.views = {
            eye: np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (256, 1, 3)) for eye in ARMS
        }

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.closed = True

    def command_grippers(self, opening_m: dict[str, float]) -> None:
        self.commands.append(dict(opening_m))
        self._gap.update(opening_m)

    def snapshot(self) -> PeripheralReading:
        now = time.monotonic_ns()
        self._ring.push(np.zeros(12), now)
        return PeripheralReading(
            views={eye: v.copy() for eye, v in self.views.items()},
            views_stamp_ns=now,
            wrench=self._ring.window(),
            wrench_stamp_ns=now,
            gripper_gap_m=dict(self._gap),
        )
