"""Bearer tokens for the V2X service: one per vehicle or fleet, each with scopes, stored hashed.

A token reads ``clapv2x_<id>_<secret>``: the id (8 hex digits) finds the record, the secret (32 random bytes,
URL-safe base64) proves it. The store keeps only the SHA-256 of the secret. That is enough for a random 256-bit
secret, which no dictionary holds and no search reaches; a slow password hash would only slow every request down.
The plain token is shown once, when it is made, and never written or logged: the service's log lines name a
token by its id.

The store is one JSON file (mode 0600), rewritten atomically under an exclusive lock, so two ``clap v2x token``
commands at once cannot lose a record; the service rereads it when its modification time changes, so a revocation
takes effect on the next request.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import re
import secrets
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

from clap.errors import ClapError
from clap.file_lock import exclusive

SCOPES = ("prompts:read", "traces:write", "admin")
PREFIX = "clapv2x"
_TOKEN = re.compile(rf"^{PREFIX}_([0-9a-f]{{8}})_([A-Za-z0-9_-]{{43}})$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,63}$")


@dataclass(frozen=True, slots=True)
class TokenRecord:
    token_id: str
    name: str  # the vehicle or fleet it was made for
    scopes: tuple[str, ...]
    secret_sha256: str
    created_at: str
    revoked_at: str | None = None

    @property
    def active(self) -> bool:
        return self.revoked_at is None

    def public(self) -> dict:
        """What ``clap v2x token list`` shows: everything but the hash."""
        out = asdict(self)
        del out["secret_sha256"]
        out["scopes"] = list(self.scopes)
        return out


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode("ascii")).hexdigest()


def check_scopes(scopes: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    scopes = tuple(dict.fromkeys(scopes))
    unknown = [s for s in scopes if s not in SCOPES]
    if unknown or not scopes:
        raise ClapError(f"scopes {list(scopes)!r}: expected one or more of {', '.join(SCOPES)}")
    return scopes


class TokenStore:
    """The token file of one service."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._cache: tuple[int, dict[str, TokenRecord]] | None = None

    # ------------------------------------------------------------------------------------------------ reading
    def _read(self) -> dict[str, TokenRecord]:
        try:
            doc = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise ClapError(f"{self.path}: the token file cannot be read ({exc}); restore it or make new "
                            "tokens") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("tokens"), list):
            raise ClapError(f"{self.path}: expected a JSON object with a 'tokens' list")
        out = {}
        for entry in doc["tokens"]:
            try:
                record = TokenRecord(**{**entry, "scopes": tuple(entry["scopes"])})
            except (TypeError, KeyError) as exc:
                raise ClapError(f"{self.path}: a token record is malformed ({exc})") from None
            out[record.token_id] = record
        return out

    def records(self) -> dict[str, TokenRecord]:
        """Every record by id, reread only when the file changed (a revocation is seen on the next call)."""
        try:
            stamp = self.path.stat().st_mtime_ns
        except FileNotFoundError:
            return {}
        if self._cache is None or self._cache[0] != stamp:
            self._cache = (stamp, self._read())
        return self._cache[1]

    def verify(self, token: str) -> TokenRecord | None:
        """The active record a presented token belongs to, or None (malformed, unknown, revoked or wrong)."""
        match = _TOKEN.match(token or "")
        if match is None:
            return None
        record = self.records().get(match.group(1))
        if record is None or not record.active:
            return None
        return record if hmac.compare_digest(record.secret_sha256, _digest(match.group(2))) else None

    # ------------------------------------------------------------------------------------------------ writing
    @contextmanager
    def _locked(self):
        with exclusive(self.path.with_name(f".{self.path.name}.lock")):
            yield self._read()

    def _write(self, records: dict[str, TokenRecord]) -> None:
        doc = {"tokens": [{**asdict(r), "scopes": list(r.scopes)} for r in records.values()]}
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._cache = None

    def create(self, name: str, scopes: tuple[str, ...] | list[str]) -> tuple[TokenRecord, str]:
        """A new token for ``name``: its record and the plain token, which exists only in the return value."""
        if not _NAME.match(name or ""):
            raise ClapError(f"token name {name!r}: use 1-64 letters, digits and . _ : - (a vehicle or fleet id)")
        scopes = check_scopes(scopes)
        with self._locked() as records:
            token_id = secrets.token_hex(4)
            while token_id in records:
                token_id = secrets.token_hex(4)
            secret = base64.urlsafe_b64encode(secrets.token_bytes(32)).decode("ascii").rstrip("=")
            record = TokenRecord(token_id, name, scopes, _digest(secret),
                                 datetime.now(timezone.utc).isoformat(timespec="seconds"))
            self._write({**records, token_id: record})
        return record, f"{PREFIX}_{token_id}_{secret}"

    def revoke(self, token_id: str) -> TokenRecord:
        with self._locked() as records:
            record = records.get(token_id)
            if record is None:
                raise ClapError(f"no token {token_id!r} in {self.path} (`clap v2x token list` shows the ids)")
            if record.active:
                record = replace(record, revoked_at=datetime.now(timezone.utc).isoformat(timespec="seconds"))
                self._write({**records, token_id: record})
        return record


def token_id_of(token: str) -> str | None:
    """The id part of a presented token, for log lines (never the secret); None when it is not one of ours."""
    match = _TOKEN.match(token or "")
    return match.group(1) if match else None
