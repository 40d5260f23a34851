"""API keys as the store keeps them: hashed, each with a role; and who a write is recorded as."""

import hashlib
import secrets
from dataclasses import dataclass

ROLES = ("robot", "dashboard", "operator")
KEY_PREFIX = "fa_"


@dataclass(frozen=True)
class Caller:
    name: str  # the key's name, as the audit trail records it
    role: str


def new_key() -> str:
    """256 random bits, URL-safe."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def key_hash(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()
