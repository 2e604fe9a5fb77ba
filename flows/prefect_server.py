"""One Prefect server for every ``clap`` command: started in the background by the first command, found again by the
next ones.

Without it each command starts Prefect's ephemeral API, and a command whose work is all cached spends most of its
time there (20-35 s on the 2-core VM, issue 18). The server's address and process id are kept in
``$PREFECT_HOME/clap-server.json``; a command reuses the server when that process is alive and answers ``/health``,
and starts one otherwise, under a file lock, so two commands started together share one server.

``CLAP_PREFECT_SERVER`` chooses: ``reuse`` (the default) or ``ephemeral`` (Prefect's own per-process API, nothing
left running). A ``PREFECT_API_URL`` already set (a ``prefect server start`` of your own, Prefect Cloud, the test
harness) is always used as it is.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

from clap.errors import ClapError

MODES = ("reuse", "ephemeral")
_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))
STATE_FILE = "clap-server.json"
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
    while not healthy(info.url):
        if time.monotonic() >= deadline or not _alive(info.pid):
            return None
        time.sleep(0.5)
    return ServerInfo(info.url, info.pid, info.log, info.started, reused=True)


@contextmanager
def _locked(home: Path):
    home.mkdir(parents=True, exist_ok=True)
    with open(home / "clap-server.lock", "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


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
    env = {**os.environ, "PREFECT_HOME": str(home)}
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
            _terminate(stale.pid)  # alive but not answering: two servers must not share one database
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
        return info if running else None


def use_server() -> ServerInfo | None:
    """Point this process's Prefect at the shared server (set before Prefect is imported). None when Prefect is left
    as it is: an API URL already set, or the ephemeral mode."""
    if os.environ.get("PREFECT_API_URL") or server_mode() == "ephemeral":
        return None
    info = ensure_server()
    os.environ["PREFECT_API_URL"] = info.url
    return info
