"""A robot on another machine following `promoted`, through a real router: `m2r models promote` and
`rollback` on the trainer's registry reach it and take effect at its next episode, never during one; a
robot that starts later asks `m2r trainer --serve-only` for the alias."""

from __future__ import annotations

import shutil
import signal
import subprocess
from pathlib import Path

from services.cli import main as cli
from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from services.robot.watcher import ModelWatcher
from tests.conftest import REPO, m2r_command, wait_until
from tests.e2e.fleet import stop
from tests.robot.conftest import POLICY, smoke_version
from trainer.registry import signing

FLEET = "test"
KEYS = FleetKeys(FLEET)


def robot_keys(trainer_home: Path, robot_home: Path) -> Path:
    """The robot trusts the trainer's public key (copied, as docs/deploy.md says)."""
    trusted = robot_home / "keys" / "trusted"
    trusted.mkdir(parents=True)
    shutil.copy(trainer_home / "keys" / "trainer-ed25519.pub", trusted / "trainer.pub")
    return robot_home / "keys"


def watcher(session, keys_dir: Path, robot_home: Path) -> ModelWatcher:
    # No registry directory: everything the robot knows comes over Zenoh.
    return ModelWatcher(
        session,
        KEYS,
        POLICY,
        "promoted",
        signing.trusted_keys(keys_dir),
        None,
        robot_home / "cache",
        trusted_keys_dir=keys_dir,
        alias_ask_retry_s=0.2,
    )


def test_a_robot_follows_promote_and_rollback_at_the_next_episode(router, tmp_path: Path) -> None:
    trainer_home, robot_home = tmp_path / "trainer", tmp_path / "robot"
    smoke_version(trainer_home)
    smoke_version(trainer_home)
    keys_dir = robot_keys(trainer_home, robot_home)

    def models(*args: str) -> int:
        return cli.main(
            ["models", "--home", str(trainer_home), *args, "--connect", router.endpoint, "--fleet", FLEET]
        )

    log = open(tmp_path / "serve.log", "w+b")  # noqa: SIM115 - closed below
    server = subprocess.Popen(
        m2r_command("trainer", "--serve-only", "--connect", router.endpoint, "--fleet", FLEET),
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env={"M2R_HOME": str(trainer_home), "PATH": "/usr/bin:/bin"},
    )
    session = open_session(ZenohSettings(connect=[router.endpoint], connect_timeout_s=10.0))
    w = watcher(session, keys_dir, robot_home)
    late = None
    try:
        w.start()
        # Subscribed, then asked: once the service answered "nothing promoted", no change can be missed.
        assert wait_until(lambda: w.alias_answered, 60.0), (tmp_path / "serve.log").read_bytes()[-2000:]
        assert w.select() == (None, False)

        assert models("promote", "1") == 0
        assert wait_until(lambda: w.desired() == "v0001")
        assert w.current is None  # heard, not yet taken: that happens at an episode start
        loaded, swapped = w.select()
        assert (loaded.version, swapped) == ("v0001", True) and w.counters.fetched == 1

        assert models("promote", "2") == 0
        assert wait_until(lambda: w.desired() == "v0002")
        assert w.current.version == "v0001"  # the episode running now keeps its version
        assert w.select()[0].version == "v0002" and w.counters.swaps == 1

        assert models("rollback") == 0
        assert wait_until(lambda: w.desired() == "v0001")
        loaded, swapped = w.select()
        assert (loaded.version, swapped) == ("v0001", True)
        assert w.counters.fetched == 2 and w.counters.alias_changes == 3  # v0001 again from the cache

        # A robot started after the change asks the service for the alias.
        late = watcher(session, keys_dir, tmp_path / "late-robot")
        late.start()
        assert wait_until(lambda: late.desired() == "v0001", 30.0)
        assert late.select()[0].version == "v0001" and late.counters.alias_changes == 1
    finally:
        for each in (late, w):
            if each is not None:
                each.close()
        session.close()
        try:
            code = stop(server, signal.SIGTERM, 60)
        finally:
            log.close()
    assert code == 0, (tmp_path / "serve.log").read_text()[-3000:]
