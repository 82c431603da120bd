"""The registry's errors; every message names the file or version that was wrong."""

from __future__ import annotations

from services.common.errors import M2RError


class RegistryError(M2RError):
    """A policy version cannot be written, found, or used."""


class IntegrityError(RegistryError):
    """A version's file does not match its manifest (size, sha256), is missing, or is not listed."""


class SignatureError(RegistryError):
    """A version's manifest signature is missing or does not verify with any trusted key."""


class FetchError(RegistryError):
    """A version could not be fetched over Zenoh (no reply, an error reply, a short file)."""
