"""The transport baseline's receiving side: a bare zenoh-python subscriber that takes every payload's bytes.

    python -m bench.raw_sub --endpoint EP --key 'm2r/bench/master/*/*' --expect N --out OUT.json [--nice N]

It does the least any application must do with a sample (own its bytes: `payload.to_bytes()`) and counts;
prints "ready" once subscribed and "done" once N samples arrived (or after --timeout).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import zenoh

from services.common.config import ZenohSettings
from services.common.session import open_session


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--expect", type=int, required=True)
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--nice", type=int, help="run at this nice value (set before Zenoh starts its threads)")
    args = p.parse_args()
    if args.nice is not None:  # Linux: the calling thread's; every thread started after inherits it
        try:
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
        except OSError as e:  # below 0 it needs privileges: the run says what it ran at
            print(f"raw_sub: staying at nice {os.getpriority(os.PRIO_PROCESS, 0)}: {e}", file=sys.stderr)
    state = {"n": 0, "bytes": 0, "first": 0, "last": 0}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        n = len(sample.payload.to_bytes())
        now = time.monotonic_ns()
        if not state["n"]:
            state["first"] = now
        state["n"] += 1
        state["bytes"] += n
        state["last"] = now
        if state["n"] >= args.expect:
            done.set()

    session = open_session(ZenohSettings(connect=[args.endpoint], shared_memory=False))
    sub = session.declare_subscriber(args.key, on_sample)
    print("ready", flush=True)
    cpu0 = time.process_time()
    done.wait(args.timeout)
    cpu = time.process_time() - cpu0
    sub.undeclare()
    session.close()
    args.out.write_text(
        json.dumps(
            {
                "messages": state["n"],
                "bytes": state["bytes"],
                "first_ns": state["first"],
                "last_ns": state["last"],
                "cpu_s": cpu,
                "nice": os.getpriority(os.PRIO_PROCESS, 0),
            }
        )
    )
    print("done", flush=True)


if __name__ == "__main__":
    main()
