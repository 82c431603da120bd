"""The public keys a long-running verifier trusts, re-readable after a key rotation.

    keyring = Keyring.from_dir(M2R_HOME / "keys", min_reread_s=30.0)
    verify(..., keyring.keys)
    if keyring.reread():        # after a SignatureError: True when the trusted set changed
        verify(..., keyring.keys)

A robot reads its trusted keys at start; a trainer key rotated in later (a new keys/trusted/*.pub) would
otherwise make it refuse every new version until restarted. `reread` reads the directory again
(signing.trusted_keys), at most once per `min_reread_s`, so a stream of versions signed by a stranger
cannot make it read the disk in a loop. A key removed from the directory stops being trusted at the
re-read. `generation` counts the changes, so a caller can tell "refused under the keys of then" from now.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from trainer.registry.errors import RegistryError
from trainer.registry.signing import PublicKey, trusted_keys

log = logging.getLogger("m2r.trainer.trust")


class Keyring:
    def __init__(
        self,
        keys: list[PublicKey],
        source: Path | None = None,
        *,
        min_reread_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.keys = list(keys)
        self.source = Path(source) if source is not None else None  # None: a fixed set, never re-read
        self.min_reread_s = min_reread_s
        self.generation = 0
        self.rereads = 0
        self._clock = clock
        self._last_reread: float | None = None
        self._lock = threading.Lock()

    @classmethod
    def from_dir(cls, keys_dir: Path, **kwargs) -> Keyring:
        return cls(trusted_keys(keys_dir), keys_dir, **kwargs)

    def reread_due(self) -> bool:
        if self.source is None:
            return False
        last = self._last_reread
        return last is None or self._clock() - last >= self.min_reread_s

    def reread(self) -> bool:
        """Read the source again if a re-read is due; True when the set of trusted keys changed. A source
        that cannot be read (a damaged .pub) keeps the keys of before, logged."""
        with self._lock:
            if not self.reread_due():
                return False
            self._last_reread = self._clock()
            self.rereads += 1
            try:
                fresh = trusted_keys(self.source)
            except (RegistryError, OSError) as e:
                log.error(
                    "cannot re-read the trusted keys in %s (%s); keeping the %d known",
                    self.source,
                    e,
                    len(self.keys),
                )
                return False
            if {k.key_id for k in fresh} == {k.key_id for k in self.keys}:
                return False
            added = sorted({k.key_id for k in fresh} - {k.key_id for k in self.keys})
            removed = sorted({k.key_id for k in self.keys} - {k.key_id for k in fresh})
            log.info(
                "trusted keys in %s changed: added %s, removed %s",
                self.source,
                ", ".join(added) or "none",
                ", ".join(removed) or "none",
            )
            self.keys = fresh
            self.generation += 1
            return True

    def describe(self) -> str:
        """For messages: where the keys come from."""
        return f"the trusted keys in {self.source}" if self.source is not None else "the fixed trusted keys"
