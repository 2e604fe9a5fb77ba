"""`clap v2x token` and `clap v2x serve` as a user runs them: a token printed once and stored hashed, the service
started as its own process over TLS, a revoked token refused by the running service."""

from __future__ import annotations

import json
import os
import ssl
import subprocess
import sys
import time

import httpx
import pytest
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap_cli.main import app
from tests.fixtures.v2x_registry import BACKBONE, decide, stored_pair
from tests.fixtures.v2x_server import free_port, self_signed

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_a_token_is_shown_once_stored_as_a_hash_listed_without_it_and_revoked(tmp_path):
    tokens = tmp_path / "tokens.json"
    made = invoke("v2x", "token", "create", "fleet-7", "--scope", "prompts:read", "--scope", "traces:write",
                  "--tokens", tokens)
    assert made.exit_code == 0, made.output
    token = made.output.strip().splitlines()[-1]
    assert token.startswith("clapv2x_") and token not in tokens.read_text()
    assert token.split("_", 2)[2] not in tokens.read_text()
    assert oct(tokens.stat().st_mode & 0o777) == "0o600"
    listed = json.loads(invoke("v2x", "token", "list", "--tokens", tokens, "--json").output)
    assert [(r["name"], r["scopes"], r["revoked_at"]) for r in listed] == [
        ("fleet-7", ["prompts:read", "traces:write"], None)]
    assert "secret" not in json.dumps(listed) and token.split("_")[1] == listed[0]["token_id"]
    bad = invoke("v2x", "token", "create", "x", "--scope", "prompts:write", "--tokens", tokens)
    assert bad.exit_code == 1 and "expected one or more of prompts:read, traces:write, admin" in bad.output
    assert invoke("v2x", "token", "revoke", listed[0]["token_id"], "--tokens", tokens).exit_code == 0
    assert json.loads(invoke("v2x", "token", "list", "--tokens", tokens, "--json").output)[0]["revoked_at"]
    gone = invoke("v2x", "token", "revoke", "00000000", "--tokens", tokens)
    assert gone.exit_code == 1 and "no token '00000000'" in gone.output


def test_serve_refuses_what_it_cannot_serve_in_one_line(tmp_path, sample_readonly):
    catalog = tmp_path / "catalog"
    no_tokens = invoke("v2x", "serve", "--catalog", catalog, "--roadblocks", sample_readonly.geofence)
    assert no_tokens.exit_code == 1 and "no token file" in no_tokens.output
    half_tls = invoke("v2x", "serve", "--catalog", catalog, "--roadblocks", sample_readonly.geofence,
                      "--ssl-certfile", tmp_path / "c.pem")
    assert half_tls.exit_code == 1 and "both --ssl-certfile and --ssl-keyfile" in half_tls.output
    no_map = invoke("v2x", "serve", "--catalog", catalog)
    assert no_map.exit_code == 1 and "--roadblocks FILE" in no_map.output


@pytest.mark.slow  # a fresh interpreter importing the service: seconds
def test_clap_v2x_serve_runs_as_a_process_over_tls_and_sees_a_revocation(tmp_path, sample_readonly):
    catalog_dir = tmp_path / "catalog"
    catalog = Catalog(catalog_dir)
    from clap.navsim.roadblocks import make_strategy

    roadblock = sorted(set(make_strategy("geofence", sample_readonly.geofence).roadblock_ids))[0]
    decide(catalog, roadblock, stored_pair(catalog, 1.0))
    made = invoke("v2x", "token", "create", "car-1", "--scope", "prompts:read", "--catalog", catalog_dir)
    token = made.output.strip().splitlines()[-1]
    token_id = token.split("_")[1]
    cert, key = self_signed(tmp_path)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "clap_cli.main", "v2x", "serve", "--catalog", str(catalog_dir),
                             "--roadblocks", str(sample_readonly.geofence), "--port", str(port),
                             "--ssl-certfile", str(cert), "--ssl-keyfile", str(key)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "COLUMNS": "200"})
    url = f"https://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, verify=ssl.create_default_context(cafile=str(cert))) as http:
            deadline = time.monotonic() + 60
            while True:
                try:
                    assert http.get("/healthz").status_code == 200
                    break
                except httpx.ConnectError:
                    assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
                    time.sleep(0.2)
            fetch = lambda: http.get(f"/v1/roadblocks/{roadblock}/prompt", params={"backbone": BACKBONE},  # noqa: E731
                                     headers={"Authorization": f"Bearer {token}"})
            assert fetch().status_code == 200
            assert invoke("v2x", "token", "revoke", token_id, "--catalog", catalog_dir).exit_code == 0
            assert fetch().status_code == 401
    finally:
        proc.terminate()
        output = proc.communicate(timeout=30)[0]
    assert f"on https://127.0.0.1:{port}" in output
    assert token not in output and token.split("_", 2)[2] not in output
    assert f"token {token_id} is unknown, revoked or wrong" in output  # the refusal's one line, by id
