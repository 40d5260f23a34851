"""API keys as the store keeps them: hashed, each with a role and the people whose live rows it
may supply as a stored support; and the names the service itself writes under."""

import hashlib
import re
import secrets

ROLES = ("robot", "dashboard", "operator")
KEY_PREFIX = "fa_"
AUTOMATIC = "live-quality"  # who the audit trail says made an automatic re-adaptation
FIRST_START = "first-start"  # who made the first keys
RESERVED_NAMES = (AUTOMATIC, FIRST_START)  # actors of the service itself: no key may take their names
KEY_NAME = re.compile(r"[A-Za-z0-9_.@-]{1,64}")  # matched whole (`$` would pass a final newline)
# An id, a cell (a prefix that ends at a separator, then `*`: `cell1-*` never reaches `cell10`), or `*`.
SUPPLY_PATTERN = re.compile(r"[A-Za-z0-9_.:@-]{1,128}|[A-Za-z0-9_.:@-]{0,127}[-_.:@]\*|\*")


def supply_patterns(text: str) -> tuple[str, ...]:
    """`a,cell3-*` as patterns; ValueError names a malformed one."""
    patterns = tuple(p.strip() for p in text.split(",") if p.strip())
    for p in patterns:
        if not SUPPLY_PATTERN.fullmatch(p):
            raise ValueError(
                f"a supply pattern is a person's id, a prefix that ends at a separator (- _ . : @) followed by *, "
                f"or *; not {p!r}"
            )
    return patterns


def check_key_name(name: str) -> None:
    if not KEY_NAME.fullmatch(name):
        raise ValueError(f"a key name is 1 to 64 of A-Z a-z 0-9 _ . @ -, not {name!r}")
    if name in RESERVED_NAMES:
        raise ValueError(f"{name!r} is the name the service itself writes under: choose another")


def new_key() -> str:
    """256 random bits, URL-safe."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def key_hash(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()
