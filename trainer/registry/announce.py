"""The m2r.v1.ModelAnnouncement of a version (proto/m2r/v1/models.proto): what the trainer puts on
`m2r/<fleet>/models/<policy>/announce` so robots learn of it, and how a receiver checks one against the
manifest it then fetches.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from m2r.v1 import models_pb2
from services.common import wire
from trainer.registry import store
from trainer.registry.errors import IntegrityError
from trainer.registry.signing import PublicKey, verify_signature


def build_announcement(version_dir: Path, trusted: list[PublicKey]) -> models_pb2.ModelAnnouncement:
    """The announcement of a version, built from its verified files (a version that does not verify
    is never announced)."""
    v = store.verify_version(version_dir, trusted)
    metrics = json.loads(v.files[store.METRICS])
    prov = store.Provenance.from_dict(json.loads(v.files[store.PROVENANCE]))
    return models_pb2.ModelAnnouncement(
        policy=v.manifest["policy"],
        version=v.manifest["version"],
        created_wall_ns=int(v.manifest["created_wall_ns"]),
        files=[
            models_pb2.ModelFile(path=e["path"], sha256=e["sha256"], size_bytes=e["size_bytes"])
            for e in v.manifest["files"]
        ],
        metrics={k: float(x) for k, x in metrics.items()},
        provenance=models_pb2.Provenance(
            shards=[
                models_pb2.ShardRef(episode_uid=s.episode_uid, station=s.station, sha256=s.sha256)
                for s in prov.shards
            ],
            calibration_version=prov.calibration_version,
            code_version=prov.code_version,
            parent_version=prov.parent_version,
            profile=prov.profile,
        ),
        manifest_sha256=v.manifest_sha256,
        signature=v.signature,
        signer_key_id=v.signer.key_id,
    )


def encode_announcement(announcement: models_pb2.ModelAnnouncement) -> bytes:
    return wire.encode(announcement)


def decode_announcement(payload: bytes) -> models_pb2.ModelAnnouncement:
    """Raises services.common.errors.WireError for a payload that is not an announcement."""
    return wire.decode(models_pb2.ModelAnnouncement, payload)


def check_announcement(
    announcement: models_pb2.ModelAnnouncement, manifest_bytes: bytes, trusted: list[PublicKey]
) -> None:
    """The fetched manifest is the announced one, and the announced signature over it verifies."""
    what = f"announcement of {announcement.policy}/{announcement.version}"
    digest = hashlib.sha256(manifest_bytes).hexdigest()
    if digest != announcement.manifest_sha256:
        raise IntegrityError(
            f"{what}: manifest sha256 {digest} is not the announced {announcement.manifest_sha256}"
        )
    verify_signature(manifest_bytes, announcement.signature, trusted, what)
