"""One Prefect server for every ``clap`` command: started in the background by the first command, found again by the
next ones.

Without it each command starts Prefect's ephemeral API, and a command whose work is all cached spends most of its
time there (20-35 s on the 2-core VM, issue 18). The server's address and process id are kept in
``$PREFECT_HOME/clap-server.json``; a command reuses the server when that process is alive and answers ``/health``,
and starts one otherwise, under a file lock, so two commands started together share one server.

The server refuses every API request without its auth string (Prefect's ``PREFECT_SERVER_API_AUTH_STRING``; only
``/health`` answers anyone): each start draws a new random one and keeps it in ``$PREFECT_HOME/clap-server.auth``,
readable by its owner alone (0600), and every command that uses the server sends it (``PREFECT_API_AUTH_STRING``).
It is never printed, logged or recorded in the state file. Any local user could otherwise reach the loopback port
and start a run of a served deployment with parameters of their own.

``CLAP_PREFECT_SERVER`` chooses: ``reuse`` (the default) or ``ephemeral`` (Prefect's own per-process API, nothing
left running). A ``PREFECT_API_URL`` already set (a ``prefect server start`` of your own, Prefect Cloud, the test
harness) is always used as it is.
"""

from __future__ import annotations

import base64
import json
import os
import secrets
import signal
import socket
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

from clap.errors import ClapError
from clap.file_lock import exclusive

MODES = ("reuse", "ephemeral")
_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))
STATE_FILE = "clap-server.json"
AUTH_FILE = "clap-server.auth"  # the API's auth string, 0600: only its owner's commands can use the server
START_TIMEOUT_S = 180.0  # a first start migrates a fresh SQLite database: 30-35 s measured on the 2-core VM


@dataclass(frozen=True, slots=True)
class ServerInfo:
    url: str  # the API, as PREFECT_API_URL takes it (http://127.0.0.1:PORT/api)
    pid: int
    log: str  # the server's own output
    started: str  # UTC, ISO 8601
    reused: bool = False  # found running rather than started by this call

    @property
    def ui(self) -> str:
        return self.url.removesuffix("/api")


def prefect_home() -> Path:
    return Path(os.environ.get("PREFECT_HOME") or Path.home() / ".prefect").expanduser()


def server_mode() -> str:
    mode = os.environ.get("CLAP_PREFECT_SERVER", "reuse").strip().lower() or "reuse"
    if mode not in MODES:
        raise ClapError(f"CLAP_PREFECT_SERVER={mode!r}: expected one of {', '.join(MODES)}")
    return mode


def healthy(url: str, timeout_s: float = 2.0) -> bool:
    """Whether the API at ``url`` answers its health check."""
    try:  # straight to loopback: an http_proxy in the environment must not see it
        with _DIRECT.open(f"{url}/health", timeout=timeout_s) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def read_auth(home: Path | None = None) -> str | None:
    """The auth string of the server under ``home``; None when there is none. A file other users could read or
    write is refused: the string it holds is no longer a secret, and a new start draws a fresh one."""
    path = (home or prefect_home()) / AUTH_FILE
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        return None
    except OSError as exc:  # a symbolic link (O_NOFOLLOW) or unreadable: not a file this code wrote
        raise ClapError(f"{path}: cannot read the Prefect server's auth string ({exc.strerror}); "
                        "`clap server stop` and start it again") from None
    with os.fdopen(fd, "r") as handle:
        info = os.fstat(handle.fileno())
        if info.st_uid != os.getuid() or info.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ClapError(f"{path} is mode {stat.S_IMODE(info.st_mode):o} (owner uid {info.st_uid}); expected "
                            "0600 and yours: the auth string is no longer a secret; `clap server stop` and start "
                            "it again, which draws a new one")
        return handle.read().strip() or None


def _write_auth(home: Path) -> str:
    """A new random auth string in ``home/AUTH_FILE``, created 0600 (never wider, even for a moment)."""
    secret = f"clap:{secrets.token_urlsafe(32)}"  # user:password, the form Prefect's UI asks for
    path = home / AUTH_FILE
    tmp = path.with_name(f".{AUTH_FILE}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(secret)
    os.replace(tmp, path)
    return secret


def _guarded(url: str, secret: str | None, timeout_s: float = 2.0) -> bool | None:
    """Whether the API at ``url`` refuses a request without ``secret`` and answers one with it; None when it does
    not answer in time (busy). A server started without authentication (by an older clap), or with another string,
    fails this and is replaced rather than used."""
    if not secret:
        return False

    def status(headers: dict) -> int | None:
        request = urllib.request.Request(f"{url}/admin/version", headers=headers)
        try:
            with _DIRECT.open(request, timeout=timeout_s) as response:
                return response.status
        except urllib.error.HTTPError as exc:
            return exc.code
        except (urllib.error.URLError, OSError, ValueError):
            return None

    without, with_secret = status({}), status(auth_header(secret))
    if without is None or with_secret is None:
        return None
    return without == 401 and with_secret == 200


def auth_header(secret: str) -> dict[str, str]:
    """The header Prefect's client sends for an auth string (HTTP basic: the string, base64-encoded)."""
    return {"Authorization": "Basic " + base64.b64encode(secret.encode()).decode()}


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):  # gone, or someone else's process: not ours to use
        return False
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return not stat.parent.parent.is_dir()  # no /proc (macOS): signal 0 is all there is


def _is_prefect_server(pid: int) -> bool:
    """Whether ``pid`` is a ``prefect server start`` process: a recorded pid the system reused for something else
    is neither used nor killed."""
    if not _alive(pid):
        return False
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except FileNotFoundError:
        return not Path("/proc").is_dir()
    return b"prefect" in cmdline and b"server" in cmdline and b"start" in cmdline


def _read_state(home: Path) -> ServerInfo | None:
    path = home / STATE_FILE
    try:
        data = json.loads(path.read_text())
        return ServerInfo(**{k: data[k] for k in ("url", "pid", "log", "started")})
    except FileNotFoundError:
        return None
    except (ValueError, KeyError, TypeError):
        return None  # a damaged state file: treated as no server; the next start rewrites it


def find_server(home: Path | None = None, patience_s: float = 0.0) -> ServerInfo | None:
    """The server a previous command started under ``home``, if it is still alive and healthy; a live one that does
    not answer yet (busy, or still starting) is given ``patience_s`` seconds."""
    home = home or prefect_home()
    info = _read_state(home)
    if info is None or not _is_prefect_server(info.pid):
        return None
    deadline = time.monotonic() + patience_s
    secret = read_auth(home)
    while not healthy(info.url) or (guarded := _guarded(info.url, secret)) is None:
        if time.monotonic() >= deadline or not _alive(info.pid):
            return None
        time.sleep(0.5)
    if not guarded:
        return None
    return ServerInfo(info.url, info.pid, info.log, info.started, reused=True)


def _locked(home: Path):
    return exclusive(home / "clap-server.lock")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tail(path: Path, n: int = 5) -> str:
    try:
        lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except FileNotFoundError:
        return "(no output)"
    return " | ".join(lines[-n:]) or "(no output)"


def start_server(home: Path | None = None, timeout_s: float = START_TIMEOUT_S) -> ServerInfo:
    """Start ``prefect server start`` on a free loopback port as its own session (it outlives this process), wait
    until it answers, and record it under ``home``."""
    home = home or prefect_home()
    home.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    log = home / "clap-server.log"
    # through the environment, never the command line (which every local user can read in ps)
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_API_AUTH_STRING": _write_auth(home)}
    env.pop("PREFECT_API_URL", None)
    with open(log, "wb") as out:  # this start's output only: an error quotes its own lines
        proc = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                                 "--port", str(port), "--analytics-off"],
                                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
    deadline = time.monotonic() + timeout_s
    try:
        while not healthy(url, timeout_s=1.0):
            if proc.poll() is not None:
                raise ClapError(f"the Prefect server exited with code {proc.returncode} before answering at {url}: "
                                f"{_tail(log)} (log {log}); set CLAP_PREFECT_SERVER=ephemeral to run without one")
            if time.monotonic() > deadline:
                raise ClapError(f"the Prefect server did not answer at {url} within {timeout_s:.0f} s: "
                                f"{_tail(log)} (log {log}); set CLAP_PREFECT_SERVER=ephemeral to run without one")
            time.sleep(0.25)
        guarded = _guarded(url, read_auth(home), timeout_s=10.0)
        if guarded is None:
            raise ClapError(f"the Prefect server at {url} answered /health but not its API within 10 s: "
                            f"{_tail(log)} (log {log}); set CLAP_PREFECT_SERVER=ephemeral to run without one")
        if not guarded:
            raise ClapError(f"the Prefect server at {url} answered an API request without its auth string "
                            "(PREFECT_SERVER_API_AUTH_STRING had no effect); it was stopped rather than left open to "
                            "every local user")
    except BaseException:
        # its own session never sees this command's Ctrl-C, and it is not recorded yet: stop it here
        _terminate(proc.pid)
        raise
    info = ServerInfo(url, proc.pid, str(log), datetime.now(timezone.utc).isoformat(timespec="seconds"))
    state = home / STATE_FILE
    tmp = state.with_suffix(".tmp")
    tmp.write_text(json.dumps({k: v for k, v in asdict(info).items() if k != "reused"}, indent=1))
    os.replace(tmp, state)
    return info


def ensure_server(home: Path | None = None) -> ServerInfo:
    """The running server under ``home``, or a new one (under a lock: commands started together share one)."""
    home = home or prefect_home()
    with _locked(home):
        found = find_server(home, patience_s=30.0)
        if found is not None:
            return found
        stale = _read_state(home)
        if stale is not None and _is_prefect_server(stale.pid):
            # alive but not answering, or answering without asking for the auth string: two servers must not
            # share one database
            _terminate(stale.pid)
        return start_server(home)


def _terminate(pid: int, wait_s: float = 15.0) -> None:
    try:
        os.killpg(pid, signal.SIGTERM)  # the server's whole process group: it was started as its own session
    except (ProcessLookupError, PermissionError):
        return
    deadline = time.monotonic() + wait_s
    while _alive(pid) and time.monotonic() < deadline:
        try:
            os.waitpid(pid, os.WNOHANG)  # reaps it when this process started it
        except ChildProcessError:
            pass
        time.sleep(0.1)
    if _alive(pid):
        try:
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def stop_server(home: Path | None = None) -> ServerInfo | None:
    """Stop the server recorded under ``home``; None when none was running."""
    home = home or prefect_home()
    with _locked(home):
        info = _read_state(home)
        running = info is not None and _is_prefect_server(info.pid)
        if running:
            _terminate(info.pid)
        (home / STATE_FILE).unlink(missing_ok=True)
        (home / AUTH_FILE).unlink(missing_ok=True)  # no secret outlives its server
        return info if running else None


def use_server() -> ServerInfo | None:
    """Point this process's Prefect at the shared server, with its auth string (set before Prefect is imported;
    worker processes inherit both). None when Prefect is left as it is: an API URL already set, or the ephemeral
    mode."""
    if os.environ.get("PREFECT_API_URL") or server_mode() == "ephemeral":
        return None
    info = ensure_server()
    secret = read_auth()
    if secret is None:  # removed between the check and now: a `clap server stop` ran meanwhile
        raise ClapError(f"the Prefect server's auth string {prefect_home() / AUTH_FILE} is gone; run the command "
                        "again")
    os.environ["PREFECT_API_AUTH_STRING"] = secret
    os.environ["PREFECT_API_URL"] = info.url
    return info
