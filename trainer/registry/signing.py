"""Ed25519 keys for signing policy versions (the `cryptography` package).

Under M2R_HOME/keys/ (made on first use):
    trainer-ed25519.key   the trainer's private key, PKCS#8 PEM, mode 0600; never leaves this machine
    trainer-ed25519.pub   its public key, SubjectPublicKeyInfo PEM: copy it to robots' keys/trusted/
    trusted/*.pub         other public keys this machine trusts (e.g. a robot trusting the trainer)

A key's id is the first 16 hex digits of the sha256 of its 32 raw public bytes.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from trainer.fsutil import atomic_write_bytes, fsync_dir
from trainer.registry.errors import RegistryError, SignatureError

KEY_NAME = "trainer-ed25519"
TRUSTED_DIR = "trusted"


def key_id(public_key: Ed25519PublicKey) -> str:
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


@dataclass(frozen=True)
class PublicKey:
    key: Ed25519PublicKey
    source: str  # where it was read from, for messages

    @property
    def key_id(self) -> str:
        return key_id(self.key)

    def verifies(self, signature: bytes, data: bytes) -> bool:
        try:
            self.key.verify(signature, data)
        except InvalidSignature:
            return False
        return True

    def pem(self) -> bytes:
        return self.key.public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )


@dataclass(frozen=True)
class Signer:
    private_key: Ed25519PrivateKey

    @property
    def public(self) -> PublicKey:
        return PublicKey(self.private_key.public_key(), "signer")

    @property
    def key_id(self) -> str:
        return self.public.key_id

    def sign(self, data: bytes) -> bytes:
        return self.private_key.sign(data)

    @classmethod
    def generate(cls) -> Signer:
        return cls(Ed25519PrivateKey.generate())


def load_or_create_signer(keys_dir: Path) -> Signer:
    """The trainer's signing key under `keys_dir`, generated on first use (safe against a concurrent
    first use: the private key file is published with a hard link, which never overwrites)."""
    keys_dir = Path(keys_dir)
    keys_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    private_path = keys_dir / f"{KEY_NAME}.key"
    if not private_path.exists():
        fresh = Ed25519PrivateKey.generate()
        pem = fresh.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        tmp = keys_dir / f".{KEY_NAME}.{os.getpid()}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, pem)
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, private_path)
        except FileExistsError:
            pass  # another process made it first: use theirs
        finally:
            tmp.unlink()
        fsync_dir(keys_dir)
    signer = Signer(_read_private(private_path))
    public_path = keys_dir / f"{KEY_NAME}.pub"
    if not public_path.exists() or load_public_key(public_path).key_id != signer.key_id:
        atomic_write_bytes(public_path, signer.public.pem())
    return signer


def _read_private(path: Path) -> Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as e:
        raise RegistryError(f"{path}: not a PEM private key: {e}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise RegistryError(f"{path}: not an Ed25519 private key")
    return key


def load_public_key(path: Path) -> PublicKey:
    try:
        key = serialization.load_pem_public_key(Path(path).read_bytes())
    except (ValueError, TypeError) as e:
        raise RegistryError(f"{path}: not a PEM public key: {e}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise RegistryError(f"{path}: not an Ed25519 public key")
    return PublicKey(key, str(path))


def trusted_keys(keys_dir: Path) -> list[PublicKey]:
    """This machine's own public key (if any) and every keys/trusted/*.pub."""
    keys_dir = Path(keys_dir)
    paths = [keys_dir / f"{KEY_NAME}.pub", *sorted((keys_dir / TRUSTED_DIR).glob("*.pub"))]
    return [load_public_key(p) for p in paths if p.exists()]


def verify_signature(data: bytes, signature: bytes, trusted: list[PublicKey], what: str) -> PublicKey:
    """The trusted key that signed `data`; SignatureError naming `what` when none did."""
    if not trusted:
        raise SignatureError(f"{what}: no trusted public keys to verify against")
    for key in trusted:
        if key.verifies(signature, data):
            return key
    ids = ", ".join(k.key_id for k in trusted)
    raise SignatureError(f"{what}: the signature does not verify with any trusted key ({ids})")
