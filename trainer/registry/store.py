"""Policy versions on disk: one immutable, signed directory per version.

    M2R_HOME/models/<policy>/<version>/        version = v0001, v0002, ...
        <network>.safetensors                  weights, one file per network (e.g. GraspCap.local)
        config.json                            every network's kind + config: rebuilds them with no
                                               training config; plus the policy's routing (subtasks)
        normalization.json                     trainer.normalization stats
        metrics.json                           validation metrics, e.g. {"GraspCap.local/val_loss": 0.01}
        provenance.json                        shards (uid, station, sha256), calibration and code version,
                                               parent version, profile
        manifest.json                          policy, version, signer key id, sha256 + size of every file
        manifest.sig                           raw ed25519 signature of manifest.json's bytes
    M2R_HOME/models/<policy>/latest.json, promoted.json   alias pointers (trainer.registry.aliases)

A version is written into a hidden temp directory (every file fsynced, mode 0444), renamed into place in
one step and made read-only (0555); it is never modified afterwards. Loading verifies the signature, then
the file list, sizes and sha256s, and only then parses anything; weights are read with safetensors only.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib.metadata
import json
import math
import os
import re
import secrets
import subprocess
import time
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from safetensors import SafetensorError
from safetensors.torch import load as weights_from_bytes  # tensors only, never code
from torch import nn

from services.common.errors import ConfigError
from services.common.keys import KeySpaceError, check_name
from trainer.fsutil import fsync_dir, write_file_synced
from trainer.networks import build_network, network_record
from trainer.registry.errors import IntegrityError, RegistryError, SignatureError
from trainer.registry.signing import PublicKey, Signer, verify_signature

MANIFEST = "manifest.json"
SIGNATURE = "manifest.sig"
CONFIG = "config.json"
NORMALIZATION = "normalization.json"
METRICS = "metrics.json"
PROVENANCE = "provenance.json"
WEIGHTS_SUFFIX = ".safetensors"
MANIFEST_FORMAT = "m2r.model-manifest/1"
CONFIG_FORMAT = "m2r.policy-config/1"
PROVENANCE_FORMAT = "m2r.provenance/1"
VERSION_RE = re.compile(r"^v(\d{4,})$")
_NETWORK_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_LOCK = ".lock"


@dataclass
class ShardRef:
    episode_uid: str
    station: str
    sha256: str


@dataclass
class Provenance:
    shards: list[ShardRef] = field(default_factory=list)
    calibration_version: str = ""
    code_version: str = ""  # filled from code_version() when empty
    parent_version: str = ""  # the version fine-tuned from; "" when trained from scratch
    profile: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"format": PROVENANCE_FORMAT, **asdict(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Provenance:
        if data.get("format") != PROVENANCE_FORMAT:
            raise RegistryError(f"provenance format {data.get('format')!r} is not {PROVENANCE_FORMAT!r}")
        fields = {k: v for k, v in data.items() if k != "format"}
        fields["shards"] = [ShardRef(**s) for s in fields.get("shards", [])]
        return cls(**fields)


def code_version() -> str:
    """`git describe --always --dirty` of this checkout, else the installed package's version."""
    repo = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        return f"m2r {importlib.metadata.version('m2r')}"
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def version_name(number: int) -> str:
    return f"v{number:04d}"


def version_number(name: str) -> int:
    m = VERSION_RE.match(name)
    if not m:
        raise RegistryError(f"{name!r} is not a version name (v0001, v0002, ...)")
    return int(m.group(1))


def models_root(home: Path) -> Path:
    return Path(home) / "models"


def policy_dir(root: Path, policy: str) -> Path:
    try:
        return Path(root) / check_name("policy", policy)
    except KeySpaceError as e:
        raise RegistryError(str(e)) from None


def list_policies(root: Path) -> list[str]:
    root = Path(root)
    return (
        sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
        if root.exists()
        else []
    )


def list_versions(root: Path, policy: str) -> list[str]:
    """The policy's version names, oldest first (hidden temp directories are not versions)."""
    d = policy_dir(root, policy)
    if not d.exists():
        return []
    names = [p.name for p in d.iterdir() if p.is_dir() and VERSION_RE.match(p.name)]
    return sorted(names, key=version_number)


@contextlib.contextmanager
def policy_lock(root: Path, policy: str) -> Iterator[Path]:
    """Exclusive lock over one policy's directory (version numbering, alias updates)."""
    d = policy_dir(root, policy)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / _LOCK, "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield d
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _json_bytes(data: Any, what: str) -> bytes:
    try:
        return (json.dumps(data, indent=1, sort_keys=True, allow_nan=False) + "\n").encode()
    except ValueError as e:
        raise RegistryError(f"{what}: not representable as JSON ({e}); NaN and inf are not allowed") from None


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# -- writing -----------------------------------------------------------------------------------------------


def write_version(
    root: Path,
    policy: str,
    networks: Mapping[str, nn.Module],
    *,
    signer: Signer,
    normalization: Mapping[str, Any],
    metrics: Mapping[str, float],
    provenance: Provenance,
    extra_config: Mapping[str, Any] | None = None,
) -> Path:
    """Write a new version of `policy` under `root` (= M2R_HOME/models) and point `latest` at it.

    `networks` maps a file-safe name (e.g. "GraspCap.local") to a registered network (trainer.networks);
    `extra_config` is merged into config.json (the trainer puts the subtask routing there)."""
    from trainer.registry import aliases  # aliases imports this module

    if not networks:
        raise RegistryError("a version needs at least one network")
    for m in metrics.values():
        if not isinstance(m, int | float) or not math.isfinite(m):
            raise RegistryError(f"metrics must be finite numbers, got {dict(metrics)}")
    files: dict[str, bytes] = {}
    records: dict[str, dict[str, Any]] = {}
    for name, model in networks.items():
        if not _NETWORK_RE.match(name):
            raise RegistryError(f"network name {name!r} must be 1-64 of A-Z a-z 0-9 _ . - (it names a file)")
        try:
            record = network_record(model)
        except ConfigError as e:
            raise RegistryError(f"network {name!r}: {e}") from None
        weights = name + WEIGHTS_SUFFIX
        state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
        files[weights] = safetensors.torch.save(state, metadata={"network": name, "kind": record["kind"]})
        records[name] = {**record, "weights": weights}
    prov = Provenance(**{**asdict(provenance), "shards": list(provenance.shards)})
    prov.code_version = prov.code_version or code_version()
    files[NORMALIZATION] = _json_bytes(dict(normalization), NORMALIZATION)
    files[METRICS] = _json_bytes(dict(metrics), METRICS)
    files[PROVENANCE] = _json_bytes(prov.to_dict(), PROVENANCE)

    with policy_lock(root, policy) as pdir:
        existing = list_versions(root, policy)
        version = version_name(version_number(existing[-1]) + 1 if existing else 1)
        config = {**(extra_config or {}), "format": CONFIG_FORMAT, "policy": policy, "version": version}
        config["networks"] = records
        files[CONFIG] = _json_bytes(config, CONFIG)
        manifest = {
            "format": MANIFEST_FORMAT,
            "policy": policy,
            "version": version,
            "created_wall_ns": time.time_ns(),
            "signer_key_id": signer.key_id,
            "files": [
                {"path": p, "sha256": _sha256(b), "size_bytes": len(b)} for p, b in sorted(files.items())
            ],
        }
        manifest_bytes = _json_bytes(manifest, MANIFEST)
        files[MANIFEST] = manifest_bytes
        files[SIGNATURE] = signer.sign(manifest_bytes)

        tmp = pdir / f".tmp-{version}-{os.getpid()}-{secrets.token_hex(4)}"
        tmp.mkdir()
        try:
            for p, b in files.items():
                write_file_synced(tmp / p, b, mode=0o444)
            fsync_dir(tmp)
            os.rename(tmp, pdir / version)  # the commit point: the version appears whole or not at all
        except BaseException:
            for p in files:
                (tmp / p).unlink(missing_ok=True)
            tmp.rmdir()
            raise
        final = pdir / version
        os.chmod(final, 0o555)
        fsync_dir(pdir)
        aliases.write_alias_locked(pdir, "latest", version, replaced=existing[-1] if existing else "")
    return final


# -- verifying and loading ---------------------------------------------------------------------------------


@dataclass
class VerifiedFiles:
    """A version's bytes, exactly as verified: parse these, never re-read the files."""

    path: Path
    manifest: dict[str, Any]
    manifest_bytes: bytes
    signature: bytes
    signer: PublicKey
    files: dict[str, bytes]

    @property
    def manifest_sha256(self) -> str:
        return _sha256(self.manifest_bytes)


def verify_manifest(
    manifest_bytes: bytes, signature: bytes, trusted: list[PublicKey], where: Path
) -> tuple[dict[str, Any], PublicKey]:
    """Check the signature, then parse the manifest; errors name the file under `where`."""
    signer = verify_signature(manifest_bytes, signature, trusted, str(where / SIGNATURE))
    try:
        manifest = json.loads(manifest_bytes)
    except ValueError as e:
        raise IntegrityError(f"{where / MANIFEST}: not JSON: {e}") from None
    if manifest.get("format") != MANIFEST_FORMAT:
        raise IntegrityError(
            f"{where / MANIFEST}: format {manifest.get('format')!r} is not {MANIFEST_FORMAT!r}"
        )
    for entry in manifest.get("files", []):
        p = entry.get("path", "")
        if not isinstance(p, str) or "/" in p or p.startswith(".") or p in (MANIFEST, SIGNATURE):
            raise IntegrityError(f"{where / MANIFEST}: bad file entry {entry!r}")
    return manifest, signer


def check_file(where: Path, entry: Mapping[str, Any], data: bytes) -> None:
    path = where / entry["path"]
    if len(data) != entry["size_bytes"]:
        raise IntegrityError(f"{path}: {len(data)} bytes, the manifest says {entry['size_bytes']}")
    digest = _sha256(data)
    if digest != entry["sha256"]:
        raise IntegrityError(f"{path}: sha256 {digest} does not match the manifest's {entry['sha256']}")


def verify_version(
    path: Path, trusted: list[PublicKey], *, expect: tuple[str, str] | None = None
) -> VerifiedFiles:
    """Verify a version directory: signature over manifest.json, the manifest's policy and version against
    the directory (or `expect` = (policy, version)), no missing or extra files, every size and sha256."""
    path = Path(path)
    for name in (MANIFEST, SIGNATURE):
        if not (path / name).is_file():
            err = SignatureError if name == SIGNATURE else IntegrityError
            raise err(f"{path / name}: missing")
    manifest_bytes = (path / MANIFEST).read_bytes()
    signature = (path / SIGNATURE).read_bytes()
    manifest, signer = verify_manifest(manifest_bytes, signature, trusted, path)
    policy, version = expect or (path.parent.name, path.name)
    if (manifest.get("policy"), manifest.get("version")) != (policy, version):
        raise IntegrityError(
            f"{path / MANIFEST}: signed for {manifest.get('policy')}/{manifest.get('version')}, "
            f"found as {policy}/{version}"
        )
    listed = {e["path"]: e for e in manifest["files"]}
    present = {p.name for p in path.iterdir()} - {MANIFEST, SIGNATURE}
    if extra := sorted(present - listed.keys()):
        raise IntegrityError(f"{path / extra[0]}: not in the manifest (unexpected files: {', '.join(extra)})")
    if missing := sorted(listed.keys() - present):
        raise IntegrityError(f"{path / missing[0]}: listed in the manifest but missing")
    files = {}
    for name, entry in listed.items():
        data = (path / name).read_bytes()
        check_file(path, entry, data)
        files[name] = data
    return VerifiedFiles(path, manifest, manifest_bytes, signature, signer, files)


@dataclass
class ModelVersion:
    """A verified, loaded version: its JSON documents and every network's weights (CPU tensors)."""

    path: Path
    policy: str
    version: str
    manifest: dict[str, Any]
    manifest_sha256: str
    signature: bytes
    signer_key_id: str
    config: dict[str, Any]
    normalization: dict[str, Any]
    metrics: dict[str, float]
    provenance: Provenance
    weights: dict[str, dict[str, torch.Tensor]] = field(repr=False)

    @property
    def network_names(self) -> list[str]:
        return list(self.config["networks"])

    def build(self, name: str) -> nn.Module:
        """Network `name` rebuilt from config.json with its weights, in eval mode."""
        if name not in self.config["networks"]:
            raise RegistryError(f"{self.path}: no network {name!r}; has {', '.join(self.network_names)}")
        record = self.config["networks"][name]
        try:
            model = build_network(record["kind"], record["config"])
            model.load_state_dict(self.weights[name], strict=True)
        except (ConfigError, RuntimeError) as e:
            raise RegistryError(f"{self.path / record['weights']}: cannot rebuild {name!r}: {e}") from None
        return model.eval()

    def build_all(self) -> dict[str, nn.Module]:
        return {name: self.build(name) for name in self.network_names}


def load_version(
    path: Path, trusted: list[PublicKey], *, expect: tuple[str, str] | None = None
) -> ModelVersion:
    """Verify (verify_version), then parse the JSON documents and the safetensors weights."""
    v = verify_version(path, trusted, expect=expect)
    path = v.path

    def doc(name: str) -> Any:
        if name not in v.files:
            raise IntegrityError(f"{path / name}: missing from the manifest")
        try:
            return json.loads(v.files[name])
        except ValueError as e:
            raise IntegrityError(f"{path / name}: not JSON: {e}") from None

    config = doc(CONFIG)
    if config.get("format") != CONFIG_FORMAT:
        raise IntegrityError(f"{path / CONFIG}: format {config.get('format')!r} is not {CONFIG_FORMAT!r}")
    weights = {}
    for name, record in config["networks"].items():
        fname = record["weights"]
        if fname not in v.files:
            raise IntegrityError(f"{path / fname}: named by config.json but not in the manifest")
        try:
            # safetensors parsed from bytes: tensors only, never code (not torch.load).
            weights[name] = weights_from_bytes(v.files[fname])
        except SafetensorError as e:
            raise IntegrityError(f"{path / fname}: not a safetensors file: {e}") from None
    return ModelVersion(
        path=path,
        policy=v.manifest["policy"],
        version=v.manifest["version"],
        manifest=v.manifest,
        manifest_sha256=v.manifest_sha256,
        signature=v.signature,
        signer_key_id=v.signer.key_id,
        config=config,
        normalization=doc(NORMALIZATION),
        metrics=doc(METRICS),
        provenance=Provenance.from_dict(doc(PROVENANCE)),
        weights=weights,
    )


def read_summary(path: Path) -> dict[str, Any]:
    """Manifest, metrics and provenance of a version, unverified (for listings; load_version to use it)."""
    path = Path(path)
    out: dict[str, Any] = {"version": path.name}
    for key, name in (("manifest", MANIFEST), ("metrics", METRICS), ("provenance", PROVENANCE)):
        try:
            out[key] = json.loads((path / name).read_bytes())
        except (OSError, ValueError) as e:
            out[key] = {"error": f"{path / name}: {e}"}
    return out
