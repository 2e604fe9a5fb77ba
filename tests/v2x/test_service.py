"""The V2X service on a real uvicorn server over loopback: lookups, prompt fetches with ETags, uploads into the
inbox, and every refusal (401, 403, 404, 409, 413, 422, 429, 400) with nothing written by a refused request and no
token in the log."""

from __future__ import annotations

import io
import logging
import multiprocessing
import pickle
import ssl
import tarfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from clap.promote.registry import Pair
from clap.v2x.pack import pack_log
from clap.v2x.service import ServiceSettings, build_app
from tests.fixtures.v2x_registry import BACKBONE, OTHER, decide, stored_pair
from tests.fixtures.v2x_server import self_signed, serving


def _app(service, **settings):
    return build_app(service["catalog"], service["strategy"], service["store"], service["inbox"],
                     ServiceSettings(**settings))


def _auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def _inside(strategy, roadblock: str) -> tuple[float, float]:
    """A point inside ``roadblock``'s geofence polygon (the geofence file's own feature)."""
    from shapely.geometry import shape

    from clap.navsim.geojson import read_features

    [feature] = [f for f in read_features(strategy.path) if str(f["properties"]["roadblock_id"]) == roadblock][:1]
    point = shape(feature["geometry"]).representative_point()
    return point.x, point.y


def test_a_vehicle_looks_up_its_roadblock_and_fetches_its_pair_then_revalidates(service):
    read = _auth(service["tokens"]["prompts:read"])
    x, y = _inside(service["strategy"], service["first"])
    with serving(_app(service)) as url, httpx.Client(base_url=url) as http:
        found = http.get("/v1/lookup", params={"x": x, "y": y, "heading": 0.3}, headers=read)
        [expected] = service["strategy"].assign(np.array([[x, y]]), [[]])  # ingestion's own assignment there
        assert found.status_code == 200 and found.json() == {"roadblock_id": expected} and expected is not None
        assert http.get("/v1/lookup", params={"x": 1e7, "y": -1e7}, headers=read).status_code == 404
        assert http.get("/v1/lookup", params={"x": "nan", "y": 0}, headers=read).status_code == 400
        assert http.get("/v1/lookup", params={"x": "one", "y": 0}, headers=read).status_code == 400

        got = http.get(f"/v1/roadblocks/{service['first']}/prompt", params={"backbone": BACKBONE}, headers=read)
        assert got.status_code == 200
        assert got.content == service["catalog"].read_file(_ref(service["pair"]))
        digest = service["pair"].path.rsplit("/", 1)[-1].split(".")[0]
        assert got.headers["etag"] == f'"{digest}"'
        assert (got.headers["x-clap-method"], got.headers["x-clap-backbone"], got.headers["x-clap-layer"]) == (
            "clap", BACKBONE, "1")
        assert got.headers["x-clap-version"] == "0" and got.headers["x-clap-promoted-at"].startswith("2026-12-24")
        again = http.get(f"/v1/roadblocks/{service['first']}/prompt", params={"backbone": BACKBONE},
                         headers={**read, "If-None-Match": got.headers["etag"]})
        assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == got.headers["etag"]

        # a roadblock without a pair runs the frozen planner; one whose pairs are another backbone's says so
        frozen = service["roadblocks"][2] if len(service["roadblocks"]) > 2 else "not-a-roadblock"
        assert http.get(f"/v1/roadblocks/{frozen}/prompt", params={"backbone": BACKBONE},
                        headers=read).status_code == 404
        other = http.get(f"/v1/roadblocks/{service['second']}/prompt", params={"backbone": BACKBONE}, headers=read)
        assert other.status_code == 409 and OTHER in other.json()["detail"]
        # an id that looks like a path never reaches a file: refused as an id, or matched by no route
        for bad in ("..", ".hidden", "a%2F..%2F..%2Fetc%2Fpasswd", "x" * 300):
            assert http.get(f"/v1/roadblocks/{bad}/prompt", params={"backbone": BACKBONE},
                            headers=read).status_code in (400, 404), bad
        assert http.get(f"/v1/roadblocks/{service['first']}/prompt", params={"backbone": "../x"},
                        headers=read).status_code == 400


def _ref(pair: Pair):
    from clap.catalog import FileRef

    return FileRef("prompt_weights", pair.path, pair.path.rsplit("/", 1)[-1].split(".")[0], 0)


def test_a_promotion_or_rollback_is_what_the_next_request_sees(service):
    read = _auth(service["tokens"]["prompts:read"])
    path = f"/v1/roadblocks/{service['first']}/prompt"
    with serving(_app(service)) as url, httpx.Client(base_url=url) as http:
        before = http.get(path, params={"backbone": BACKBONE}, headers=read).headers["etag"]
        newer = stored_pair(service["catalog"], 3.0)
        decide(service["catalog"], service["first"], newer, service["pair"])
        promoted = http.get(path, params={"backbone": BACKBONE}, headers={**read, "If-None-Match": before})
        assert promoted.status_code == 200 and promoted.headers["etag"] != before
        assert promoted.headers["x-clap-version"] == "2"
        decide(service["catalog"], service["first"], service["pair"], newer, action="rollback",
                outcome="rolled_back")
        back = http.get(path, params={"backbone": BACKBONE}, headers={**read, "If-None-Match": before})
        assert back.status_code == 304 and back.headers["x-clap-version"] == "3"
        decide(service["catalog"], service["first"], Pair(), service["pair"], action="rollback",
                outcome="rolled_back")
        assert http.get(path, params={"backbone": BACKBONE}, headers=read).status_code == 404


def test_tokens_and_scopes_are_enforced_and_the_log_never_holds_a_token(service, caplog):
    tokens = service["tokens"]
    x, y = _inside(service["strategy"], service["first"])
    lookup = {"x": x, "y": y}
    caplog.set_level(logging.WARNING, logger="clap.v2x")
    with serving(_app(service)) as url, httpx.Client(base_url=url) as http:
        missing = http.get("/v1/lookup", params=lookup)
        assert missing.status_code == 401 and missing.headers["www-authenticate"].startswith("Bearer")
        wrong = tokens["prompts:read"][:-4] + "AAAA"
        assert http.get("/v1/lookup", params=lookup, headers=_auth(wrong)).status_code == 401
        assert http.get("/v1/lookup", params=lookup, headers=_auth("not a token")).status_code == 401
        assert http.get("/v1/lookup", params=lookup, headers={"Authorization": tokens["prompts:read"]}).status_code \
            == 401  # no "Bearer"
        # a fleet's upload token cannot read prompts, a vehicle's read token cannot upload
        assert http.get("/v1/lookup", params=lookup, headers=_auth(tokens["traces:write"])).status_code == 403
        assert http.post("/v1/traces", content=b"x", headers=_auth(tokens["prompts:read"])).status_code == 403
        assert http.get("/metrics", headers=_auth(tokens["prompts:read"])).status_code == 403
        # admin holds every scope; the metrics count what was answered
        assert http.get("/v1/lookup", params=lookup, headers=_auth(tokens["admin"])).status_code == 200
        text = http.get("/metrics", headers=_auth(tokens["admin"])).text
        assert 'clap_v2x_requests_total{endpoint="/v1/lookup",status="401"} 4.0' in text
        assert 'clap_v2x_request_seconds_count{endpoint="/v1/lookup"}' in text
        assert http.get("/healthz").json()["status"] == "ok"  # no token needed to be checked on
        # a revoked token is refused on the next request
        record = service["store"].verify(tokens["prompts:read"])
        service["store"].revoke(record.token_id)
        assert http.get("/v1/lookup", params=lookup, headers=_auth(tokens["prompts:read"])).status_code == 401
    lines = [r.getMessage() for r in caplog.records if r.name == "clap.v2x"]
    assert len(lines) >= 8 and all(line.startswith("refused ") for line in lines)
    for token in tokens.values():
        secret = token.split("_", 2)[2]
        assert not any(secret in line or token in line for line in lines)
    assert any(record.token_id in line for line in lines)  # a refusal names the token by its id


def test_a_token_over_its_rate_gets_429_with_retry_after(service):
    read = _auth(service["tokens"]["prompts:read"])
    with serving(_app(service, requests_per_s=0.5, burst=3)) as url, httpx.Client(base_url=url) as http:
        codes = [http.get("/healthz").status_code] + [
            http.get(f"/v1/roadblocks/{service['first']}/prompt", params={"backbone": BACKBONE},
                     headers=read).status_code for _ in range(4)]
        assert codes == [200, 200, 200, 200, 429]
        over = http.get(f"/v1/roadblocks/{service['first']}/prompt", params={"backbone": BACKBONE}, headers=read)
        assert over.status_code == 429 and int(over.headers["retry-after"]) >= 1
        # another token has a bucket of its own
        assert http.get("/v1/lookup", params={"x": 0, "y": 0}, headers=_auth(service["tokens"]["admin"])
                        ).status_code in (200, 404)


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.exists() else []


def _archive(members: dict[str, bytes], links: dict[str, str] | None = None) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
        for name, target in (links or {}).items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            archive.addfile(info)
    return buffer.getvalue()


class _Exploit:
    def __reduce__(self):
        import os

        return os.system, ("echo owned > /tmp/clap-v2x-owned",)


def _pointing_at(sample, log: str, other: str) -> bytes:
    """``log``'s first frames with every camera path moved into ``other``'s folder."""
    with open(sample.root / "navsim_logs" / sample.split / f"{log}.pkl", "rb") as f:
        frames = pickle.load(f)[:20]  # the test's own sample; a few frames keep it under the size limit
    for frame in frames:
        for cam in frame["cams"].values():
            cam["data_path"] = cam["data_path"].replace(f"{log}/", f"{other}/", 1)
    return pickle.dumps(frames)


def test_an_upload_is_checked_by_the_reader_then_lands_whole_in_the_inbox_and_a_bad_one_writes_nothing(service):
    write = _auth(service["tokens"]["traces:write"])
    sample = service["sample"]
    logs = sorted(p.stem for p in (sample.root / "navsim_logs" / sample.split).glob("*.pkl"))
    good = pack_log(sample.root, sample.split, logs[0])
    inbox = service["inbox"]
    with serving(_app(service, max_upload_bytes=len(good) + 1000)) as url, httpx.Client(base_url=url) as http:
        def post(data: bytes):
            return http.post("/v1/traces", content=data, headers={**write, "Content-Type": "application/x-tar"})

        refused = {
            "not an archive": (post(b"plain bytes"), 400),
            "a link": (post(_archive({f"{logs[0]}.pkl": b"x"}, {f"{logs[0]}/CAM_F0/a.jpg": "/etc/passwd"})), 400),
            "a path out": (post(_archive({f"{logs[0]}.pkl": b"x", f"../{logs[0]}/CAM_F0/a.jpg": b"y"})), 400),
            "two logs": (post(_archive({"a.pkl": b"x", "b.pkl": b"y"})), 400),
            "a stray file": (post(_archive({f"{logs[0]}.pkl": b"x", "notes.txt": b"y"})), 400),
            "a pickle that runs code": (post(_archive({"evil.pkl": pickle.dumps(_Exploit())})), 422),
            "another log's files": (post(_archive({f"{logs[0]}.pkl": _pointing_at(sample, logs[0], logs[1])})), 422),
            "too large": (post(good + b"\0" * 2000), 413),
        }
        for what, (response, status) in refused.items():
            assert response.status_code == status, (what, response.status_code, response.text)
            assert response.json()["detail"], what
        assert "evil.pkl" in refused["a pickle that runs code"][0].json()["detail"]
        assert "outside its own folder" in refused["another log's files"][0].json()["detail"]
        assert not Path("/tmp/clap-v2x-owned").exists()
        assert [p for p in _listing(inbox) if not p.startswith(".")] == []  # nothing written by a refused request

        accepted = post(good)
        assert accepted.status_code == 201, accepted.text
        doc = accepted.json()
        assert doc["log_name"] == logs[0] and doc["n_frames"] > 0
        pickle_path = inbox / "navsim_logs" / "trainval" / f"{logs[0]}.pkl"
        assert pickle_path.read_bytes() == (sample.root / "navsim_logs" / sample.split / f"{logs[0]}.pkl").read_bytes()
        sent = _listing(sample.root / "sensor_blobs" / sample.split / logs[0])
        assert _listing(inbox / "sensor_blobs" / "trainval" / logs[0]) == sent
        assert post(good).status_code == 409  # a log is uploaded once
    assert not (inbox / ".staging").exists() or not any((inbox / ".staging").iterdir())



@pytest.mark.slow  # spawns checker processes, each a fresh interpreter importing clap
def test_uploads_checked_in_a_process_of_their_own_answer_as_they_do_in_a_thread(service):
    """`clap v2x serve` checks uploads in a separate process (a check in a thread stalls the worker's other
    requests): a refusal comes back with its status and reason, an accepted log lands whole, a checker that dies
    costs its upload a 503 and the next upload a fresh checker, and the processes stop with the server."""
    import os
    import signal

    write = _auth(service["tokens"]["traces:write"])
    sample = service["sample"]
    log, second = sorted(p.stem for p in (sample.root / "navsim_logs" / sample.split).glob("*.pkl"))[:2]
    others = set(multiprocessing.active_children())  # pools an earlier test in this process left running
    # a fresh checker starts an interpreter and imports the service: more than httpx's 5 s on a busy machine
    with serving(_app(service, upload_processes=1)) as url, httpx.Client(base_url=url, timeout=60) as http:
        checkers = set(multiprocessing.active_children()) - others
        assert len(checkers) == 1  # started with the server, before any upload

        def post(data: bytes):
            return http.post("/v1/traces", content=data, headers={**write, "Content-Type": "application/x-tar"})

        refused = post(_archive({"evil.pkl": pickle.dumps(_Exploit())}))
        assert refused.status_code == 422 and "evil.pkl" in refused.json()["detail"], refused.text
        assert not Path("/tmp/clap-v2x-owned").exists()
        accepted = post(pack_log(sample.root, sample.split, log))
        assert accepted.status_code == 201 and accepted.json()["log_name"] == log, accepted.text
        assert post(b"plain bytes").status_code == 400

        (checker,) = checkers
        os.kill(checker.pid, signal.SIGKILL)  # as the OOM killer would
        checker.join(10)
        lost = post(pack_log(sample.root, sample.split, second))
        assert lost.status_code == 503 and lost.headers["retry-after"], lost.text
        assert not (service["inbox"] / "navsim_logs" / "trainval" / f"{second}.pkl").exists()
        again = post(pack_log(sample.root, sample.split, second))
        assert again.status_code == 201, again.text
        checkers |= set(multiprocessing.active_children()) - others
    assert not checkers & set(multiprocessing.active_children())
    assert (service["inbox"] / "navsim_logs" / "trainval" / f"{log}.pkl").read_bytes() == \
        (sample.root / "navsim_logs" / sample.split / f"{log}.pkl").read_bytes()



def _dies_on_poison(data: bytes, inbox: str, settings):
    """An upload check that dies (as under the OOM killer) on a body starting b"POISON", halfway through staging."""
    import os

    from clap.v2x import uploads

    if data.startswith(b"POISON"):
        staging = Path(inbox) / ".staging" / f"{uploads._HOST}-{os.getpid()}-{'0' * 32}"
        staging.mkdir(parents=True)
        (staging / "half.pkl").write_bytes(data)
        os._exit(1)
    return uploads.accept_upload(data, inbox, settings)


@pytest.mark.slow  # spawns checker processes, each a fresh interpreter importing clap
def test_an_upload_that_kills_its_checker_twice_is_refused_and_what_the_dead_checker_staged_is_swept(service):
    write = _auth(service["tokens"]["traces:write"])
    sample = service["sample"]
    log = sorted(p.stem for p in (sample.root / "navsim_logs" / sample.split).glob("*.pkl"))[0]
    staging = service["inbox"] / ".staging"
    app = build_app(service["catalog"], service["strategy"], service["store"], service["inbox"],
                    ServiceSettings(upload_processes=1), check_upload=_dies_on_poison)
    with serving(app) as url, httpx.Client(base_url=url, timeout=60) as http:
        def post(data: bytes):
            return http.post("/v1/traces", content=data, headers={**write, "Content-Type": "application/x-tar"})

        first = post(b"POISON 1")
        assert first.status_code == 503 and first.headers["retry-after"] == "1", first.text
        assert not any(staging.iterdir())  # the dead checker's half-staged upload is gone
        assert post(b"POISON 1").status_code == 422  # the second death is the upload's
        children = set(multiprocessing.active_children())
        third = post(b"POISON 1")
        assert third.status_code == 422 and "twice" in third.json()["detail"]
        assert set(multiprocessing.active_children()) == children  # refused without another check
        assert post(pack_log(sample.root, sample.split, log)).status_code == 201


def test_only_staging_folders_of_this_hosts_dead_processes_are_swept(tmp_path):
    import os
    import subprocess
    import sys

    from clap.v2x.uploads import _HOST, sweep_staging

    with subprocess.Popen([sys.executable, "-c", "pass"]) as gone:
        gone.wait(30)
    staging = tmp_path / ".staging"
    dead, mine, elsewhere, unnamed = (staging / f"{_HOST}-{gone.pid}-{'a' * 32}",
                                      staging / f"{_HOST}-{os.getpid()}-{'b' * 32}",
                                      staging / f"other-host-{gone.pid}-{'c' * 32}", staging / ("d" * 32))
    for folder in (dead, mine, elsewhere, unnamed):
        (folder / "navsim_logs").mkdir(parents=True)
    assert sweep_staging(tmp_path) == 1
    assert not dead.exists() and mine.exists() and elsewhere.exists() and unnamed.exists()
    assert sweep_staging(tmp_path / "no-inbox") == 0


def test_the_service_speaks_tls_with_the_certificate_it_is_given(service, tmp_path):
    cert, key = self_signed(tmp_path)
    read = _auth(service["tokens"]["prompts:read"])
    with serving(_app(service), certfile=cert, keyfile=key) as url:
        assert url.startswith("https://")
        with httpx.Client(base_url=url, verify=ssl.create_default_context(cafile=str(cert))) as http:
            assert http.get("/healthz").status_code == 200
            assert http.get(f"/v1/roadblocks/{service['first']}/prompt", params={"backbone": BACKBONE},
                            headers=read).status_code == 200
        with httpx.Client(base_url=url) as untrusting, pytest.raises(httpx.ConnectError):
            untrusting.get("/healthz")  # the system's trust store does not hold a self-signed certificate
        with httpx.Client(base_url=url.replace("https://", "http://")) as plain, pytest.raises(httpx.HTTPError):
            plain.get("/healthz")


def test_an_upload_the_disk_cannot_take_keeps_nothing_and_says_so(service, monkeypatch):
    """A full disk while the archive is unpacked, or a failed rename after the sensor folder moved in: 507, and the
    inbox holds no part of the log (a sensor folder left behind would refuse the log's next upload as a duplicate)."""
    import errno
    import os

    import clap.v2x.uploads as uploads

    sample = service["sample"]
    log = sorted(p.stem for p in (sample.root / "navsim_logs" / sample.split).glob("*.pkl"))[0]
    archive = pack_log(sample.root, sample.split, log)
    inbox = service["inbox"]

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(uploads.shutil, "copyfileobj", full)
        with pytest.raises(uploads.UploadRefused) as refused:
            uploads.accept_upload(archive, inbox)
    assert refused.value.status == 507 and "No space left" in refused.value.reason
    assert [p for p in _listing(inbox) if not p.startswith(".")] == []

    real_rename = os.rename

    def rename(src, dst):
        if str(dst).endswith(".pkl"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_rename(src, dst)

    with monkeypatch.context() as patch:
        patch.setattr(uploads.os, "rename", rename)
        with pytest.raises(uploads.UploadRefused) as refused:
            uploads.accept_upload(archive, inbox)
    assert refused.value.status == 507
    assert not (inbox / "sensor_blobs" / "trainval" / log).exists()
    assert not list(inbox.glob("navsim_logs/*/*.pkl"))
    assert uploads.accept_upload(archive, inbox).log_name == log  # the same upload, sent again, is taken


def test_sensor_files_an_upload_killed_between_its_renames_left_are_replaced_by_the_next_upload(service):
    """The sensor folder is renamed into the inbox before the pickle: a process killed between the two leaves the
    folder alone, which ingestion never reads (it lists pickles) and the log's next upload replaces."""
    import clap.v2x.uploads as uploads

    sample = service["sample"]
    log = sorted(p.stem for p in (sample.root / "navsim_logs" / sample.split).glob("*.pkl"))[0]
    inbox = service["inbox"]
    left = inbox / "sensor_blobs" / "trainval" / log / "CAM_F0"
    left.mkdir(parents=True)
    (left / "half.jpg").write_bytes(b"left by a killed upload")
    assert uploads.accept_upload(pack_log(sample.root, sample.split, log), inbox).log_name == log
    assert _listing(inbox / "sensor_blobs" / "trainval" / log) == \
        _listing(sample.root / "sensor_blobs" / sample.split / log)


@pytest.mark.slow  # spawns checker processes, each a fresh interpreter importing clap
def test_an_upload_checker_leaves_when_its_worker_is_killed_outright(tmp_path):
    """A worker SIGKILLed never shuts its pool down; its checker process must not outlive it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "worker.py"
    script.write_text(
        "import multiprocessing, os, sys, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from clap.v2x.service import _checker_started\n"
        "if __name__ == '__main__':\n"
        "    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn'),"
        " initializer=_checker_started, initargs=(os.getpid(),))\n"
        "    print(pool.submit(os.getpid).result(), flush=True)\n"
        "    time.sleep(600)\n")
    worker = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[2])
    checker = None
    try:
        checker = int(worker.stdout.readline())
        assert _alive(checker)
        os.kill(worker.pid, signal.SIGKILL)
        worker.wait(10)
        deadline = time.monotonic() + 15
        while _alive(checker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(checker), "the checker outlived its worker"
    finally:
        worker.kill()
        worker.wait(10)
        worker.stdout.close()
        if checker is not None and _alive(checker):
            os.kill(checker, signal.SIGKILL)  # the failure is reported; the machine keeps no stray process


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has exited; only its parent's reaping is left
