"""API keys as the store keeps them: hashed, each with a role and the people whose live rows it
may supply as a stored support; and who a write is recorded as."""

import hashlib
import re
import secrets
from dataclasses import dataclass

ROLES = ("robot", "dashboard", "operator")
KEY_PREFIX = "fa_"
AUTOMATIC = "live-quality"  # who the audit trail says made an automatic re-adaptation
SUPPLY_PATTERN = re.compile(r"^[A-Za-z0-9_.:@-]{1,128}\*?$|^\*$")  # an id, a `prefix*` cell, or `*`


@dataclass(frozen=True)
class Caller:
    name: str  # the key's name, as the audit trail records it
    role: str
    supplies: tuple[str, ...] = ()  # ids and `prefix*` cells (service/store/orm.py ApiKey.supplies)

    def may_supply(self, user_id: str) -> bool:
        """Whether rows this key streamed for `user_id` may become that person's stored support: an
        operator's always (it may write any support), another key's where an operator allowed it."""
        if self.role == "operator":
            return True
        return any(user_id.startswith(p[:-1]) if p.endswith("*") else user_id == p for p in self.supplies)


def supply_patterns(text: str) -> tuple[str, ...]:
    """`a,cell3-*` as patterns; ValueError names a malformed one."""
    patterns = tuple(p.strip() for p in text.split(",") if p.strip())
    for p in patterns:
        if not SUPPLY_PATTERN.match(p):
            raise ValueError(f"a supply pattern is a person's id or a prefix followed by *, not {p!r}")
    return patterns


def new_key() -> str:
    """256 random bits, URL-safe."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def key_hash(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()
