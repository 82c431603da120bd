"""Child processes of `m2r up`: started with the m2r command, logged to files, stopped in order."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Child:
    name: str
    args: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    _log: object = field(default=None, repr=False)
    _log_start: int = field(default=0, repr=False)  # the log's size before this run: earlier runs' lines

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self._log_start = os.fstat(self._log.fileno()).st_size
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli.main", *self.args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,  # Ctrl-C reaches `m2r up` only; it stops children in order
        )

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def wait_for_text(self, text: str, timeout_s: float) -> str | None:
        """Wait until a line of the child's log contains `text`; returns the rest of that line."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            exited = self.returncode is not None  # before reading: its last lines are then in the file
            for line in self._lines_of_this_run(whole_only=not exited):
                if text in line:
                    return line.split(text, 1)[1].strip()
            if exited:
                return None
            time.sleep(0.1)
        return None

    def _lines_of_this_run(self, *, whole_only: bool) -> list[str]:
        """The lines this run wrote (the log is appended to: earlier runs' lines come first)."""
        with open(self.log_path, "rb") as f:
            f.seek(self._log_start)
            data = f.read()
        if whole_only:  # a line still being written may not hold all of its text yet
            data = data[: data.rfind(b"\n") + 1]
        return data.decode(errors="replace").splitlines()

    def stop(self, timeout_s: float = 30.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.proc.returncode
