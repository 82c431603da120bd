"""Versions over Zenoh: the trainer announces a version and serves its files; a robot fetches and verifies.

Serving: one queryable per version on `m2r/<fleet>/models/<policy>/<version>/**`. A query names one file
(`.../<version>/<file>`, the file one of the manifest's, manifest.json or manifest.sig) and carries a JSON
payload {"offset": o, "length": n}; the reply's payload is bytes [o, o+n) of the file and its attachment
is JSON {"size_bytes": total, "offset": o}. Files travel in chunks (1 MiB by default) so no message comes
near the transport's max message size. The server does not vouch for anything: the fetcher verifies.

Fetching: manifest.json and manifest.sig first (the signature is checked before any weight is asked for),
then every file, each checked against the manifest as it arrives, into a hidden temp directory under
dest/<policy>/; after a full verify_version it is renamed to dest/<policy>/<version>, the same layout as
the registry, so trainer.registry.store.load_version reads it.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import time
from pathlib import Path

import zenoh

from services.common.keys import FleetKeys
from trainer.fsutil import fsync_dir, write_file_synced
from trainer.registry import store
from trainer.registry.announce import build_announcement, encode_announcement
from trainer.registry.errors import FetchError, RegistryError
from trainer.registry.signing import PublicKey

log = logging.getLogger("m2r.trainer.publish")

CHUNK_BYTES = 1 << 20
_PROTOBUF = zenoh.Encoding.APPLICATION_PROTOBUF
_JSON = zenoh.Encoding.APPLICATION_JSON


class VersionServer:
    """Answers file queries for one version directory; `close()` undeclares the queryable."""

    def __init__(
        self, session: zenoh.Session, keys: FleetKeys, version_dir: Path, *, chunk_bytes: int
    ) -> None:
        self.dir = Path(version_dir)
        manifest = json.loads((self.dir / store.MANIFEST).read_bytes())
        self.policy, self.version = manifest["policy"], manifest["version"]
        listed = {e["path"] for e in manifest["files"]} | {store.MANIFEST, store.SIGNATURE}
        # plain names only: a manifest can never make the server read outside the version directory
        self.files = {p for p in listed if isinstance(p, str) and "/" not in p and not p.startswith(".")}
        self.chunk_bytes = chunk_bytes
        self._prefix = keys.model_file(self.policy, self.version, "")
        self.queries = 0
        self.bad_queries = 0
        # complete=True: this queryable holds every file of the version, nothing else needs asking.
        self.queryable = session.declare_queryable(
            keys.model_files(self.policy, self.version), self._on_query, complete=True
        )

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._answer(query)
        finally:
            query.drop()  # the query is final now, not when Python collects the object

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        name = key[len(self._prefix) :] if key.startswith(self._prefix) else ""
        try:
            if name not in self.files:
                raise RegistryError(f"{key}: not a file of {self.policy}/{self.version} (ask for one file)")
            request = json.loads(query.payload.to_bytes()) if query.payload else {}
            offset = int(request.get("offset", 0))
            length = min(int(request.get("length", self.chunk_bytes)), self.chunk_bytes)
            if offset < 0 or length < 0:
                raise RegistryError(f"{key}: bad range offset={offset} length={length}")
            with open(self.dir / name, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                data = os.pread(f.fileno(), length, offset)
        except (RegistryError, ValueError, TypeError, AttributeError, OSError) as e:
            self.bad_queries += 1
            log.warning("bad model-file query %s: %s", key, e)
            query.reply_err(str(e).encode())
            return
        self.queries += 1
        attachment = json.dumps({"size_bytes": size, "offset": offset}).encode()
        query.reply(
            query.key_expr, data, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM, attachment=attachment
        )

    def close(self) -> None:
        self.queryable.undeclare()


def serve_version(
    session: zenoh.Session, keys: FleetKeys, version_dir: Path, *, chunk_bytes: int = CHUNK_BYTES
) -> VersionServer:
    return VersionServer(session, keys, version_dir, chunk_bytes=chunk_bytes)


def publish_announcement(
    session: zenoh.Session, keys: FleetKeys, version_dir: Path, trusted: list[PublicKey]
) -> None:
    """Put the version's ModelAnnouncement (verified first) on the policy's announce key."""
    ann = build_announcement(version_dir, trusted)
    session.put(
        keys.model_announce(ann.policy),
        encode_announcement(ann),
        encoding=_PROTOBUF.with_schema("m2r.v1.ModelAnnouncement"),
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def _get_chunk(
    session: zenoh.Session, key: str, offset: int, length: int, timeout_s: float
) -> tuple[bytes, int]:
    """One chunk of a served file. A query that finds no queryable returns at once with no reply (a
    server that has just started may not be routed yet), so it is asked again until timeout_s."""
    request = json.dumps({"offset": offset, "length": length}).encode()
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            replies = session.get(key, payload=request, encoding=_JSON, timeout=timeout_s)
            for reply in replies:
                if reply.ok is None:
                    text = reply.err.payload.to_bytes().decode("utf-8", errors="replace")
                    raise FetchError(f"{key}: the server answered an error: {text}")
                sample = reply.ok
                meta = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
                if "size_bytes" not in meta:
                    raise FetchError(f"{key}: a reply without the file's size")
                return sample.payload.to_bytes(), int(meta["size_bytes"])
        except zenoh.ZError as e:
            raise FetchError(f"{key}: query failed: {e}") from None
        if time.monotonic() + 0.1 > deadline:
            raise FetchError(f"{key}: no reply within {timeout_s} s (is the trainer serving this version?)")
        time.sleep(0.1)


def _get_file(session: zenoh.Session, key: str, chunk_bytes: int, timeout_s: float, max_bytes: int) -> bytes:
    parts: list[bytes] = []
    offset, size = 0, None
    while size is None or offset < size:
        data, size = _get_chunk(session, key, offset, chunk_bytes, timeout_s)
        if size > max_bytes:
            raise FetchError(f"{key}: {size} bytes, more than the {max_bytes} allowed")
        if not data and offset < size:
            raise FetchError(f"{key}: the server sent nothing at offset {offset} of {size}")
        parts.append(data)
        offset += len(data)
    blob = b"".join(parts)
    if len(blob) != size:
        raise FetchError(f"{key}: got {len(blob)} bytes of {size}")
    return blob


def fetch_version(
    session: zenoh.Session,
    keys: FleetKeys,
    policy: str,
    version: str,
    dest_root: Path,
    trusted: list[PublicKey],
    *,
    timeout_s: float = 10.0,
    chunk_bytes: int = CHUNK_BYTES,
    max_file_bytes: int = 4 << 30,
) -> Path:
    """Fetch `policy`/`version` into dest_root/<policy>/<version>, verified; returns that directory.

    Raises FetchError (nothing came), SignatureError or IntegrityError (something came, and it is wrong;
    the message names the file). An already present version is verified and returned."""
    store.version_number(version)
    pdir = store.policy_dir(dest_root, policy)
    final = pdir / version
    if final.exists():
        store.verify_version(final, trusted)
        return final

    def get(name: str) -> bytes:
        return _get_file(
            session, keys.model_file(policy, version, name), chunk_bytes, timeout_s, max_file_bytes
        )

    manifest_bytes, signature = get(store.MANIFEST), get(store.SIGNATURE)
    manifest, _ = store.verify_manifest(manifest_bytes, signature, trusted, final)
    if (manifest.get("policy"), manifest.get("version")) != (policy, version):
        raise RegistryError(
            f"{final / store.MANIFEST}: is for {manifest.get('policy')}/{manifest.get('version')}"
        )
    pdir.mkdir(parents=True, exist_ok=True)
    tmp = pdir / f".fetch-{version}-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        write_file_synced(tmp / store.MANIFEST, manifest_bytes, 0o444)
        write_file_synced(tmp / store.SIGNATURE, signature, 0o444)
        for entry in manifest["files"]:
            data = get(entry["path"])
            store.check_file(final, entry, data)  # name the file where it will live
            write_file_synced(tmp / entry["path"], data, 0o444)
        fsync_dir(tmp)
        store.verify_version(tmp, trusted, expect=(policy, version))
        try:
            os.rename(tmp, final)
        except OSError:
            if not final.is_dir():
                raise
            store.verify_version(final, trusted)  # a concurrent fetch got there first
            _remove(tmp)
            return final
    except BaseException:
        _remove(tmp)
        raise
    os.chmod(final, 0o555)
    fsync_dir(pdir)
    return final


def _remove(tmp: Path) -> None:
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
