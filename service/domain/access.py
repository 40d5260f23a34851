"""API keys by role. A robot controller predicts; a dashboard reads; an operator may do both and
also writes.

The check is a dictionary lookup of the key's SHA-256 in memory (no database on the hot path); the
process reloads its key ring from the store whenever the change feed reports a key change.
"""

from service.errors import Forbidden, Unauthorized
from service.store.keys import ROLES, key_hash
from service.values import Caller

ANONYMOUS = Caller("anonymous", "operator")  # every caller when auth is off (loopback only)


def roles_for(role: str) -> list[str]:
    """The roles that may call a route of `role`: itself, and operators, who may do everything."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    return [role] if role == "operator" else [role, "operator"]


class KeyRing:
    """The active keys of the store, by hash. Replaced whole, so readers never see half a reload.

    A header value seen before is looked up as it arrived (bytes) in a memo of accepted ones, which
    skips decoding and hashing on the hot path. The table and its memo are one snapshot, replaced
    together: a lookup reads both from the snapshot it started with, so a key that a reload revokes
    meanwhile can land only in the old memo, never in the new one, and is refused from the moment
    the reload is applied."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self._snapshot: tuple[dict[str, Caller], dict[bytes, Caller]] = ({}, {})
        self._by_name: dict[str, Caller] = {}

    def replace(self, by_hash: dict[str, Caller]) -> None:
        self._snapshot = (by_hash, {})
        self._by_name = {c.name: c for c in by_hash.values()}

    def active(self, key_name: str) -> bool:
        """Whether a key of this name is active now (always, with auth off)."""
        return not self.enabled or key_name in self._by_name

    def may_supply(self, key_name: str, user_id: str) -> bool:
        """Whether the active key of this name may supply `user_id`'s stored support now (its
        grant as the store has it; a revoked key supplies nobody). Everyone, with auth off."""
        if not self.enabled:
            return True
        caller = self._by_name.get(key_name)
        return caller is not None and caller.may_supply(user_id)

    def caller(self, headers) -> Caller:
        """The caller named by an `Authorization: Bearer <key>` header among the raw ASGI headers."""
        if not self.enabled:
            return ANONYMOUS
        by_hash, seen = self._snapshot
        value = None
        for k, v in headers:
            if k == b"authorization":
                value = v
                break
        if value is None:
            raise Unauthorized("send an API key: Authorization: Bearer <key>")
        found = seen.get(value)
        if found is not None:
            return found
        scheme, _, key = value.decode("latin-1").partition(" ")
        if scheme.lower() != "bearer" or not key.strip():
            raise Unauthorized("the Authorization header must be: Bearer <key>")
        found = by_hash.get(key_hash(key.strip()))
        if found is None:
            raise Unauthorized("unknown or revoked API key")
        if len(seen) < 4 * len(by_hash) + 16:  # one value per key, give or take spacing
            seen[value] = found
        return found

    def check(self, headers, roles: list[str]) -> Caller:
        """The caller of these raw headers if their role is among `roles`."""
        caller = self.caller(headers)
        if caller.role not in roles:
            raise Forbidden(roles, caller.name, caller.role)
        return caller
