"""One Prefect server shared by every clap command (orchestration/server.py): a real ``prefect server start`` on
loopback, started by the first command, found again by the next, shared by commands started together, stopped by
``clap server stop``; and the ephemeral path left as it was."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest

from clap.errors import ClapError
from orchestration import server as prefect_server
from orchestration.server import (AUTH_FILE, STATE_FILE, auth_header, find_server, healthy, read_auth, server_mode,
                                  stop_server)


def clap(args, home, timeout=300, **extra):
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "CLAP_PREFECT_SERVER")}
    env.update(PREFECT_HOME=str(home), **extra)
    return subprocess.run([sys.executable, "-m", "clap_cli.main", *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_the_mode_is_checked(monkeypatch):
    monkeypatch.setenv("CLAP_PREFECT_SERVER", "shared")
    with pytest.raises(ClapError, match="expected one of reuse, ephemeral"):
        server_mode()
    monkeypatch.delenv("CLAP_PREFECT_SERVER")
    assert server_mode() == "reuse"


def _record(home, url, pid):
    (home / STATE_FILE).write_text(json.dumps({"url": url, "pid": pid, "log": "x",
                                               "started": "2026-01-01T00:00:00+00:00"}))


def test_only_a_live_prefect_server_counts_and_only_it_is_stopped(tmp_path):
    """A real /health answers on loopback throughout, so only the process checks can refuse a record: a damaged
    file, a dead pid, a zombie, and a live process that is not a Prefect server (a pid the system reused), which
    must not be killed either."""
    class Health(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.end_headers()
            self.wfile.write(b"true")

        def log_message(self, *args):
            pass

    httpd = HTTPServer(("127.0.0.1", 0), Health)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{httpd.server_port}/api"
    try:
        assert healthy(url) and find_server(tmp_path) is None
        (tmp_path / STATE_FILE).write_text("{not json")
        assert find_server(tmp_path) is None
        dead = subprocess.Popen([sys.executable, "-c", "pass"])
        dead.wait()
        _record(tmp_path, url, dead.pid)
        assert find_server(tmp_path) is None
        zombie = subprocess.Popen([sys.executable, "-c", "pass"])
        stat = Path(f"/proc/{zombie.pid}/stat")
        for _ in range(200):  # exited but not reaped: signal 0 still reaches it
            if stat.read_text().rsplit(")", 1)[1].split()[0] == "Z":
                break
            time.sleep(0.05)
        assert not prefect_server._alive(zombie.pid)
        zombie.wait()
        other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            _record(tmp_path, url, other.pid)
            assert find_server(tmp_path) is None
            assert stop_server(tmp_path) is None and other.poll() is None
        finally:
            other.kill()
            other.wait()
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert not healthy("http://127.0.0.1:9/api", timeout_s=0.5)


def test_an_api_url_already_set_or_the_ephemeral_mode_is_left_alone(monkeypatch, tmp_path):
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    monkeypatch.setattr(prefect_server, "ensure_server", lambda *a: pytest.fail("no server may be started"))
    monkeypatch.setenv("CLAP_PREFECT_SERVER", "ephemeral")
    assert prefect_server.use_server() is None and "PREFECT_API_URL" not in os.environ
    monkeypatch.setenv("CLAP_PREFECT_SERVER", "reuse")
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    assert prefect_server.use_server() is None and os.environ["PREFECT_API_URL"] == "http://127.0.0.1:4200/api"


def test_an_auth_file_others_could_read_is_refused(tmp_path):
    assert read_auth(tmp_path) is None
    (tmp_path / AUTH_FILE).write_text("clap:secret")
    (tmp_path / AUTH_FILE).chmod(0o644)
    with pytest.raises(ClapError, match=f"{AUTH_FILE} is mode 644 .*expected 0600"):
        read_auth(tmp_path)
    (tmp_path / AUTH_FILE).chmod(0o600)
    assert read_auth(tmp_path) == "clap:secret"


def test_a_server_that_answers_without_the_auth_string_is_not_used(tmp_path):
    """A live server recorded under the home, healthy, but open to anyone (started by an older clap, or without
    the setting taking effect): never handed to a command."""
    class Open(BaseHTTPRequestHandler):
        guarded = False

        def do_GET(self):
            ok = self.path == "/api/health" or not self.guarded or \
                self.headers.get("Authorization") == auth_header("clap:s3cret")["Authorization"]
            self.send_response(200 if ok else 401)
            self.end_headers()
            self.wfile.write(b"true")

        def log_message(self, *args):
            pass

    httpd = HTTPServer(("127.0.0.1", 0), Open)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{httpd.server_port}/api"
    fd = os.open(tmp_path / AUTH_FILE, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"clap:s3cret")
    os.close(fd)
    try:
        assert prefect_server._guarded(url, "clap:s3cret") is False
        Open.guarded = True
        assert prefect_server._guarded(url, "clap:s3cret") is True
        assert prefect_server._guarded(url, "clap:other") is False
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert prefect_server._guarded("http://127.0.0.1:9/api", "clap:s3cret", timeout_s=0.5) is None


def _api(url: str, headers: dict | None = None) -> tuple[int, bytes]:
    """POST /flow_runs/filter as a plain HTTP client: the status and the body."""
    import urllib.error

    request = urllib.request.Request(f"{url}/flow_runs/filter", data=b"{}", method="POST",
                                     headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(request, timeout=10) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


@pytest.mark.slow
def test_commands_share_one_server_that_outlives_them_until_stopped(sample, tmp_path):
    home = tmp_path / "prefect"
    try:
        # two commands started together: one starts the server, the other waits on the lock and finds it
        starts = [subprocess.Popen([sys.executable, "-m", "clap_cli.main", "server", "start"], text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   env={**{k: v for k, v in os.environ.items()
                                           if k not in ("PREFECT_API_URL", "CLAP_PREFECT_SERVER")},
                                        "PREFECT_HOME": str(home)}) for _ in range(2)]
        outputs = sorted(p.communicate(timeout=300)[0] for p in starts)
        assert all(p.returncode == 0 for p in starts), outputs
        assert outputs[0].startswith("already running") and outputs[1].startswith("started"), outputs
        record = json.loads((home / STATE_FILE).read_text())
        assert f"pid {record['pid']}" in outputs[0] and f"pid {record['pid']}" in outputs[1]
        # the API refuses a client without the auth string; the string is its owner's alone
        auth = home / AUTH_FILE
        assert auth.stat().st_mode & 0o777 == 0o600
        secret = auth.read_text()
        assert len(secret) > 40 and secret not in json.dumps(record)
        assert _api(record["url"])[0] == 401
        assert _api(record["url"], {"Authorization": "Basic " + "Y2xhcDp3cm9uZw=="})[0] == 401  # clap:wrong
        assert healthy(record["url"])  # /health answers anyone: how a command finds the server

        ingest = ["ingest", "--navsim-root", sample.root, "--split", sample.split, "--roadblocks", sample.geofence,
                  "--catalog", tmp_path / "cat"]
        first = clap(ingest, home)
        assert first.returncode == 0, first.stdout + first.stderr
        assert "3 logs (0 cached, 3 read)" in first.stdout and "started a Prefect server" not in first.stderr
        t0 = time.perf_counter()
        again = clap(ingest, home)
        took = time.perf_counter() - t0
        assert again.returncode == 0 and "3 cached" in again.stdout, again.stdout + again.stderr
        # the runs went to the shared server's database, not to an ephemeral one: it holds both ingest runs
        assert json.loads((home / STATE_FILE).read_text())["pid"] == record["pid"]
        code, body = _api(record["url"], auth_header(secret))
        assert code == 200
        runs = [r for r in json.loads(body) if r["state_type"] == "COMPLETED"]
        assert len(runs) >= 2, runs
        status = clap(["server", "status"], home)
        assert status.returncode == 0 and f"pid {record['pid']}" in status.stdout
        # never printed, never logged: no file under the Prefect home but its own holds it (the server's log and
        # database included), nor any command's output
        said = "".join(outputs) + first.stdout + first.stderr + again.stdout + again.stderr + status.stdout
        assert secret not in said
        forms = (secret.encode(), auth_header(secret)["Authorization"].split()[1].encode())  # as is, and as sent
        holding = [p for p in home.rglob("*") if p.is_file() and p != auth
                   and any(form in p.read_bytes() for form in forms)]
        assert holding == []
        print(f"no-op ingest rerun against the shared server: {took:.1f} s")  # a figure, never an assertion
    finally:
        stopped = clap(["server", "stop"], home)
    assert stopped.returncode == 0 and "stopped the server" in stopped.stdout, stopped.stdout + stopped.stderr
    assert not (home / STATE_FILE).exists() and not (home / AUTH_FILE).exists() and find_server(home) is None
    assert not prefect_server._alive(record["pid"])  # gone, or a zombie its new parent has yet to reap


@pytest.mark.slow
def test_a_failing_server_is_one_clear_line(sample, tmp_path):
    """A server that cannot start (here: its database is unreachable) fails the command with the server's words."""
    home = tmp_path / "prefect"
    result = clap(["ingest", "--navsim-root", sample.root, "--split", sample.split, "--catalog", tmp_path / "c"],
                  home, PREFECT_SERVER_DATABASE_CONNECTION_URL="postgresql+asyncpg://nobody@127.0.0.1:9/none")
    assert result.returncode == 1
    assert "the Prefect server exited" in result.stderr or "did not answer" in result.stderr, result.stderr
    assert "CLAP_PREFECT_SERVER=ephemeral" in result.stderr and len(result.stderr.strip().splitlines()) == 1
