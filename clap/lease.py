"""One writer of a catalog at a time: the lease a refresh holds for its whole run.

Two refreshes on one catalog would each plan from the same state and both write: the append-only tables would
hold their rows twice and both would pay for the same labels. So a refresh takes the catalog's lease when it starts
and a second one refuses at once, naming the run that holds it.

- **A local catalog**: an exclusive ``flock`` on ``<root>/_clap_lease``. The kernel drops it when the holding
  process ends, however it ends (SIGKILL, the OOM killer), so a killed refresh never leaves a stale lock for its
  rerun to clear. The holder's name is written beside it in ``_clap_lease.json`` for the refusal message. The
  descriptor is close-on-exec and the project's worker pools are spawned, so no child keeps it after its parent.
- **A catalog on an object store** has no file lock: the lease is a log of events in the ``catalog_lease`` table,
  one commit each, ordered by Delta's atomic commits. Replayed in commit order, an acquire takes the lease when it
  is free, and is void when another live lease holds it; so of two refreshes that append an acquire at the same
  moment, exactly one reads its own as the holder. The holder renews it every ``renew_s``; a lease not renewed for
  ``ttl_s`` (its holder died) is free, and one whose holder was a dead process on this same host is free at once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import uuid
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pyarrow as pa

from clap.catalog import Catalog, Lineage
from clap.errors import ClapError

log = logging.getLogger(__name__)
LOCK_NAME, HOLDER_NAME = "_clap_lease", "_clap_lease.json"
TABLE = "catalog_lease"
DEFAULT_TTL_S, DEFAULT_RENEW_S = 900.0, 60.0
_held: dict[str, list] = {}  # root -> [release, depth]: a refresh's stage flows take it again in its process
_guard = threading.Lock()


class CatalogHeld(ClapError):
    """Another run holds the catalog's lease."""


@dataclass(frozen=True, slots=True)
class Holder:
    what: str  # "refresh run 1f3c... (crimson-otter)", "clap doctor --repair"
    pid: int
    host: str
    since: str  # UTC, ISO 8601

    @classmethod
    def here(cls, what: str) -> "Holder":
        return cls(what, os.getpid(), socket.gethostname(), _now().isoformat(timespec="seconds"))

    def describe(self) -> str:
        return f"{self.what}, pid {self.pid} on {self.host}, since {self.since}"

    def gone(self) -> bool:
        """Its process is known to have ended: it ran on this host and no such process lives."""
        return self.host == socket.gethostname() and process_gone(self.pid)


def process_gone(pid: int) -> bool:
    """No process ``pid`` lives on this host (another user's process counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


@contextlib.contextmanager
def hold(catalog: Catalog, what: str, *, ttl_s: float = DEFAULT_TTL_S, renew_s: float = DEFAULT_RENEW_S,
         on_object_store: bool | None = None) -> Iterator[None]:
    """Hold ``catalog``'s lease for the block; raise CatalogHeld, naming the holder, if another process has it.

    Re-entrant in one process (a refresh holds it while its stage flows run). ``on_object_store``: use the log
    lease even for a local catalog (tests)."""
    log_lease = ("://" in catalog.root) if on_object_store is None else on_object_store
    with _guard:
        entry = _held.get(catalog.root)
        if entry is not None:
            entry[1] += 1
        else:
            me = Holder.here(what)
            release = (_LogLease(catalog, me, ttl_s, renew_s).acquire() if log_lease
                       else _acquire_file(Path(catalog.root), me))
            _held[catalog.root] = [release, 1]
    try:
        yield
    finally:
        with _guard:
            entry = _held[catalog.root]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[catalog.root]
                entry[0]()


def refuse_if_held(catalog: Catalog, what: str) -> None:
    """Raise CatalogHeld when another process holds the lease (a check, not a hold: for read-mostly commands)."""
    with hold(catalog, what):
        pass


def _refusal(root: str, theirs: Holder | None, me: Holder) -> CatalogHeld:
    who = theirs.describe() if theirs is not None else "another process (it has not written its name yet)"
    return CatalogHeld(f"the catalog {root} is held by {who}; {me.what} refuses to start beside it. Wait for "
                       "that run to finish (or stop it), then run again")


# ------------------------------------------------------------------------------------------- a local catalog
def _acquire_file(root: Path, me: Holder):
    import fcntl

    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        try:
            theirs = Holder(**json.loads((root / HOLDER_NAME).read_text()))
        except (FileNotFoundError, json.JSONDecodeError, TypeError):
            theirs = None
        raise _refusal(str(root), theirs, me) from None
    tmp = root / f".{HOLDER_NAME}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(asdict(me)))
    os.replace(tmp, root / HOLDER_NAME)

    def release() -> None:
        with contextlib.suppress(FileNotFoundError):
            (root / HOLDER_NAME).unlink()
        os.close(fd)  # closing the descriptor drops the flock

    return release


# ------------------------------------------------------------------------------------ a catalog on an object store
@dataclass(frozen=True, slots=True)
class LeaseState:
    lease_id: str
    holder: Holder
    expires_at: datetime


def replay(events: list[dict]) -> LeaseState | None:
    """The live lease after ``events`` (commit order), or None. An acquire wins when nothing holds the lease, when
    the holder's lease had expired by the acquire's time, or when it breaks that very lease (its holder was gone);
    otherwise it is void. Renewals and releases count only from the holder."""
    live: LeaseState | None = None
    for e in events:
        at = datetime.fromisoformat(e["at"])
        if e["event"] == "acquire":
            if live is None or at > live.expires_at or e.get("breaks") == live.lease_id:
                live = LeaseState(e["lease_id"], Holder(**e["holder"]), datetime.fromisoformat(e["expires_at"]))
        elif live is not None and e["lease_id"] == live.lease_id:
            live = (None if e["event"] == "release" else
                    LeaseState(live.lease_id, live.holder, datetime.fromisoformat(e["expires_at"])))
    return live


class _LogLease:
    def __init__(self, catalog: Catalog, me: Holder, ttl_s: float, renew_s: float) -> None:
        self.catalog, self.me, self.ttl, self.renew_s = catalog, me, timedelta(seconds=ttl_s), renew_s
        self.lease_id = uuid.uuid4().hex
        self._stop = threading.Event()

    def _events(self) -> list[dict]:
        if self.catalog.version(TABLE) is None:
            return []
        records = sorted(self.catalog.history(TABLE), key=lambda r: r.version)
        return [r.lineage.extra["lease"] for r in records if r.lineage is not None and "lease" in r.lineage.extra]

    def _append(self, event: str, breaks: str | None = None) -> None:
        now = _now()
        e = {"lease_id": self.lease_id, "event": event, "holder": asdict(self.me), "at": now.isoformat(),
             "expires_at": (now + self.ttl).isoformat(), "breaks": breaks}
        row = {**{k: e[k] for k in ("lease_id", "event", "at", "expires_at", "breaks")},
               "holder_json": json.dumps(e["holder"])}
        self.catalog.write_table(TABLE, pa.Table.from_pylist([row], schema=self.catalog.spec.get(TABLE).schema),
                                 Lineage(producer="clap.lease", code_version="", config_hash="",
                                         extra={"lease": e}), mode="append")

    def acquire(self):
        for attempt in range(3):
            live = replay(self._events())
            breaks = None
            if live is not None and live.expires_at >= _now():
                if not live.holder.gone():
                    raise _refusal(self.catalog.root, live.holder, self.me)
                breaks = live.lease_id
            try:
                self._append("acquire", breaks)
                break
            except Exception:  # two first commits of the table at once: one made it; read it and decide again
                if attempt == 2:
                    raise
        live = replay(self._events())  # the commit order decides between two that wrote at once
        if live is None or live.lease_id != self.lease_id:
            raise _refusal(self.catalog.root, live.holder if live else None, self.me)
        renewer = threading.Thread(target=self._renew, name="clap-lease-renew", daemon=True)
        renewer.start()

        def release() -> None:
            self._stop.set()
            renewer.join(timeout=30)
            self._append("release")

        return release

    def _renew(self) -> None:
        while not self._stop.wait(self.renew_s):
            try:
                self._append("renew")
            except Exception as exc:  # the store is unreachable for a while: the next renewal tries again
                log.warning("could not renew the lease of %s: %s", self.catalog.root, exc)


def _now() -> datetime:
    return datetime.now(timezone.utc)
