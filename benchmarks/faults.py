"""A refresh killed with SIGKILL at each commit point, then run again: nothing lost, nothing twice, nothing paid twice.

    python -m benchmarks.faults --world DIR --out DIR [--points all|quick|NAME@K,...] [--mode batch|sync]
        [--last] [--until STAGE]

1. An uninterrupted refresh of the world (labeling by Claude through the real SDK against the fake Messages API on
   loopback, served from this process so it outlives every kill) records each commit point it passes
   (clap.faults): the reference catalog and the list of points.
2. For each chosen point (every point's first arrival; with ``--last`` also its last where it recurs), a fresh catalog and the
   same refresh in its own process group, killed with SIGKILL by the fault hook when it arrives there. Then
   ``clap doctor`` (damage must be none; orphans are expected), the same ``clap refresh`` again (it must
   complete), ``clap doctor --repair`` and ``clap doctor`` (it must be healthy), and the comparison: every table
   equals the reference row for row (timings and run ids aside), and no request reached the fake API twice.

Every command runs as a user runs it (``python -m clap_cli.main``), against one Prefect server started for the run.
Writes DIR/faults.json and prints one line per point.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

# the quick subset the test suite runs: a Delta commit killed mid-write, and the batch labeler killed right after
# its create returned (chosen by kind before any result; the whole set runs from the command above)
QUICK = ("table:quarantine:streamed@1", "label:batch:created@1")
# columns that say when or how long, or name a run: they differ between any two runs
VOLATILE_SUFFIXES = ("_seconds", "_at")
VOLATILE = {"batch_id", "intent_id", "budget_key", "recorded_at", "decided_at", "trained_at"}
COMMAND_TIMEOUT_S = 900


@dataclass(frozen=True, slots=True)
class Point:
    name: str
    at: int  # the arrival (1 = first) the kill waits for

    @property
    def label(self) -> str:
        return f"{self.name}@{self.at}"

    @classmethod
    def parse(cls, text: str) -> "Point":
        name, _, at = text.rpartition("@")
        return cls(name, int(at)) if name and at.isdigit() else cls(text, 1)


@dataclass(slots=True)
class Trial:
    point: str
    killed: bool = False  # the hook fired there and the process died of SIGKILL
    doctor_after_kill: list[str] = field(default_factory=list)  # damage lines (orphans are expected)
    orphans_after_kill: int = 0
    rerun_ok: bool = False
    orphans_repaired: int = 0
    doctor_final: list[str] = field(default_factory=list)
    differences: list[str] = field(default_factory=list)
    requests: int = 0  # paid requests the kill and the rerun sent together
    double_sent: int = 0
    seconds: float = 0.0
    error: str = ""

    @property
    def survived(self) -> bool:
        return (self.killed and self.rerun_ok and not self.doctor_after_kill and not self.doctor_final
                and not self.differences and self.double_sent == 0 and not self.error)


class _LazyOracle:
    """Answers as a good model would, from the world's oracle: built on the first request, from the routes the
    reference catalog has ingested by then (route ids are the same in every catalog of the world)."""

    def __init__(self, world: Path, catalog: Path) -> None:
        self.world, self.catalog, self._answer, self._lock = world, catalog, None, threading.Lock()

    def __call__(self, body):
        with self._lock:
            if self._answer is None:
                from clap.catalog import Catalog
                from tests.fakes.messages_api import OracleAnswerer

                routes = Catalog(self.catalog).read_table("routes").to_pandas()
                labels = pd.read_parquet(self.world / "oracle" / "labels.parquet")
                self._answer = OracleAnswerer.from_oracle(labels, list(routes.itertuples(index=False)))
        return self._answer(body)


def paid_requests(api) -> list[str]:
    """One key per paid request the fake got: a sync message's body, or each request of a batch create by its
    custom_id (listing, polls and result downloads are free)."""
    keys = []
    for r in api.requests:
        if r.method != "POST" or not isinstance(r.body, dict):
            continue
        if r.path == "/v1/messages":
            keys.append("message:" + json.dumps(r.body, sort_keys=True))
        elif r.path == "/v1/messages/batches":
            keys.extend("batch:" + q.get("custom_id", "") for q in r.body.get("requests") or [])
    return keys


class _Router:
    """The fake API the server answers with: a new one for every refresh and its rerun, so no state of the fake
    (its prompt cache, its batch ids) carries from one trial to the next."""

    def __init__(self, make) -> None:
        self.make, self.api, self.base_url = make, None, None

    def fresh(self):
        self.api = self.make()
        self.api.base_url = self.base_url  # its batch results URLs point at this server
        return self.api

    def __call__(self, request):
        return self.api(request)


class Harness:
    def __init__(self, world: Path, out: Path, mode: str = "batch", until: str = "report") -> None:
        self.world, self.out, self.mode, self.until = world.resolve(), out.resolve(), mode, until
        self.out.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "PREFECT_HOME": str(self.out / "prefect"), "CLAP_PREFECT_SERVER": "reuse",
                    "PREFECT_LOGGING_LEVEL": "WARNING", "ANTHROPIC_API_KEY": "fake-key"}
        self.env.pop("PREFECT_API_URL", None)  # the server this run starts, not the caller's
        self.env.pop("CLAP_FAULTS", None)
        self.router = None
        self._server = None

    # ------------------------------------------------------------------ the run's services
    def __enter__(self) -> "Harness":
        from tests.fakes.messages_api import FakeMessagesAPI
        from tests.fakes.messages_server import serve

        oracle = _LazyOracle(self.world, self.out / "reference" / "catalog")
        self.router = _Router(lambda: FakeMessagesAPI(oracle, in_progress_polls=1))
        self._server = serve(self.router)
        self.router.base_url = self.env["ANTHROPIC_BASE_URL"] = self._server.__enter__()
        started = self.clap("server", "start")
        if started.returncode != 0:
            raise SystemExit(f"could not start the Prefect server: {started.stdout}{started.stderr}")
        return self

    def __exit__(self, *exc) -> None:
        self.clap("server", "stop")
        self._server.__exit__(*exc)

    def clap(self, *args: str, faults: dict | None = None) -> subprocess.CompletedProcess:
        env = dict(self.env)
        if faults is not None:
            env["CLAP_FAULTS"] = json.dumps(faults)
        # its own session: the fault hook's SIGKILL takes the command's process group, never this one
        return subprocess.run([sys.executable, "-m", "clap_cli.main", *args], env=env, capture_output=True, text=True,
                              timeout=COMMAND_TIMEOUT_S, start_new_session=True, cwd=Path(__file__).parent.parent)

    # ------------------------------------------------------------------ configs
    def config(self, name: str) -> Path:
        """The refresh.yaml of one trial: the world's quick config, Claude in ``mode`` against the fake API, the
        catalog and report under DIR/<name>/."""
        from clap.refresh.template import world_config

        folder = self.out / name
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        path = folder / "refresh.yaml"
        values = yaml.safe_load(world_config(self.world, path, quick=True, methods=("frozen", "clap")))
        values["labeling"].update(labeler="claude", budget_usd=50.0,
                                  settings={"mode": self.mode, "batch_poll_s": 0.2, "max_retries": 0,
                                            "requests_per_minute": 6000.0})
        values["augment"]["conditions"] = ["rain"]
        values["until"] = self.until
        path.write_text(yaml.safe_dump(values))
        return path

    # ------------------------------------------------------------------ the reference run
    def reference(self) -> list[str]:
        """The uninterrupted refresh, recording every commit point it passes, in order."""
        config = self.config("reference")
        record = self.out / "reference" / "faults"
        record.mkdir()
        api = self.router.fresh()
        t0 = time.perf_counter()
        run = self.clap("refresh", "--config", str(config), faults={"dir": str(record), "record": True})
        if run.returncode != 0:
            raise SystemExit(f"the reference refresh failed: {run.stdout[-2000:]}{run.stderr[-2000:]}")
        self.reference_seconds = time.perf_counter() - t0
        self.reference_requests = paid_requests(api)
        return (record / "points.log").read_text().split()

    # ------------------------------------------------------------------ one kill
    def trial(self, point: Point, index: int) -> Trial:
        result = Trial(point.label)
        t0 = time.perf_counter()
        name = f"trial-{index:03d}"
        config = self.config(name)
        catalog = self.out / name / "catalog"
        faults = self.out / name / "faults"
        faults.mkdir()
        api = self.router.fresh()  # the kill's run and its rerun share it, as they share the real API
        try:
            killed = self.clap("refresh", "--config", str(config),
                               faults={"dir": str(faults), "kill": point.name, "at": point.at})
            fired = (faults / "killed").read_text().split("\t")[0] if (faults / "killed").exists() else ""
            result.killed = killed.returncode == -signal.SIGKILL and fired == point.name
            if not result.killed:
                result.error = (f"not killed at {point.label} (exit {killed.returncode}, hook fired at "
                                f"{fired or 'nothing'}): {killed.stderr[-500:]}")
                return result
            damage, orphans = self.doctor(catalog)
            result.doctor_after_kill, result.orphans_after_kill = damage, orphans
            rerun = self.clap("refresh", "--config", str(config))
            result.rerun_ok = rerun.returncode == 0
            if not result.rerun_ok:
                result.error = f"the rerun failed: {(rerun.stdout + rerun.stderr)[-1500:]}"
                return result
            repaired = self.clap("doctor", "--catalog", str(catalog), "--repair", "--json")
            result.orphans_repaired = len(json.loads(repaired.stdout or "{}").get("removed", []))
            damage, orphans = self.doctor(catalog)
            result.doctor_final = damage + ([f"{orphans} orphans left after --repair"] if orphans else [])
            result.differences = compare(self.out / "reference" / "catalog", catalog)
            sent = paid_requests(api)
            result.requests = len(sent)
            result.double_sent = sum(n - 1 for n in Counter(sent).values() if n > 1)
            if Counter(sent) != Counter(self.reference_requests):
                result.differences.append(f"paid requests: {len(sent)} sent, the reference sent "
                                          f"{len(self.reference_requests)}")
        except subprocess.TimeoutExpired as exc:
            result.error = f"a command ran past {COMMAND_TIMEOUT_S} s: {exc.cmd}"
        finally:
            result.seconds = round(time.perf_counter() - t0, 1)
        return result

    def doctor(self, catalog: Path) -> tuple[list[str], int]:
        """(damage lines, orphan count) of ``clap doctor --json``."""
        run = self.clap("doctor", "--catalog", str(catalog), "--json")
        if run.returncode not in (0, 1, 3):
            return [f"clap doctor failed ({run.returncode}): {run.stderr[-500:]}"], 0
        problems = json.loads(run.stdout)["problems"]
        damage = [f"{p['kind']}: {p['path']}: {p['reason']}" for p in problems if p["kind"] != "orphan"]
        return damage, sum(p["kind"] == "orphan" for p in problems)


# ---------------------------------------------------------------------------------------------- comparison
def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    keep = [c for c in df.columns if c not in VOLATILE and not c.endswith(VOLATILE_SUFFIXES)]
    df = df[keep].copy()
    for c in df.columns:
        if df[c].dtype == object:
            df[c] = [_frozen(v) for v in df[c]]
    return df.sort_values(list(df.columns), key=lambda s: s.map(repr)).reset_index(drop=True)


def _frozen(value):
    if isinstance(value, (list, tuple, np.ndarray)):
        return tuple(_frozen(v) for v in value)
    return value


def compare(reference: Path, trial: Path) -> list[str]:
    """One line per table whose rows differ from the reference's (as a multiset: a duplicate is a difference)."""
    from clap.catalog import Catalog

    ref, got = Catalog(reference), Catalog(trial)
    out = []
    for name, spec in sorted(ref.spec.datasets.items()):
        if spec.kind != "table":
            continue
        a_version, b_version = ref.version(name), got.version(name)
        if a_version is None or b_version is None:
            if (a_version is None) != (b_version is None):
                out.append(f"{name}: written in {'the trial' if a_version is None else 'the reference'} only")
            continue
        a, b = _comparable(ref.read_table(name).to_pandas()), _comparable(got.read_table(name).to_pandas())
        if len(a) != len(b):
            dup = int(b.duplicated().sum())
            out.append(f"{name}: {len(b)} rows, the reference has {len(a)}" + (f" ({dup} duplicated)" if dup else ""))
            continue
        for col in a.columns:
            x, y = a[col], b[col]
            if pd.api.types.is_float_dtype(x) and pd.api.types.is_float_dtype(y):
                same = np.allclose(x.to_numpy(), y.to_numpy(), rtol=1e-9, atol=0.0, equal_nan=True)
            else:
                same = [repr(u) for u in x] == [repr(v) for v in y]
            if not same:
                out.append(f"{name}.{col}: differs from the reference")
    return out


# ------------------------------------------------------------------------------------------------ choosing
def choose(points: list[str], which: str, last: bool = False) -> list[Point]:
    """Every point's first arrival ("all"; with ``last``, also its last where it recurs); the suite's subset
    ("quick"); or the named ones."""
    counts = Counter(points)
    if which == "all":
        chosen = []
        for name in dict.fromkeys(points):
            chosen.append(Point(name, 1))
            if last and counts[name] > 1:
                chosen.append(Point(name, counts[name]))
        return chosen
    wanted = [Point.parse(t) for t in (QUICK if which == "quick" else which.split(","))]
    missing = [p.label for p in wanted if counts[p.name] < p.at]
    if missing:
        raise SystemExit(f"the reference refresh never reached {', '.join(missing)}; it passed "
                         f"{', '.join(sorted(counts))}")
    return wanted


def run(world: Path, out: Path, which: str = "all", mode: str = "batch", last: bool = False,
        until: str = "report", progress=print) -> dict:
    with Harness(world, out, mode, until) as harness:
        points = harness.reference()
        chosen = choose(points, which, last)
        progress(f"reference refresh: {harness.reference_seconds:.0f} s, {len(points)} commit point arrivals of "
                 f"{len(set(points))} kinds, {len(harness.reference_requests)} paid requests; killing at "
                 f"{len(chosen)} points")
        trials = []
        for i, point in enumerate(chosen):
            trial = harness.trial(point, i)
            trials.append(trial)
            progress(f"[{i + 1}/{len(chosen)}] {point.label}: {'survived' if trial.survived else 'FAILED'} "
                     f"({trial.seconds:.0f} s; {trial.orphans_after_kill} orphans after the kill, "
                     f"{trial.orphans_repaired} repaired; {trial.requests} paid requests, {trial.double_sent} twice)"
                     + ("" if trial.survived else f": {trial.error or trial.doctor_after_kill or trial.doctor_final or trial.differences}"))
            if trial.survived:  # a failed trial's catalog stays for a look
                shutil.rmtree(out / f"trial-{i:03d}", ignore_errors=True)
    doc = {"world": str(world), "mode": mode, "which": which, "until": until, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "reference_seconds": round(harness.reference_seconds, 1), "arrivals": len(points),
           "kinds": sorted(set(points)), "reference_requests": len(harness.reference_requests),
           "kill_points": len(trials), "survived": sum(t.survived for t in trials),
           "double_sent": sum(t.double_sent for t in trials), "trials": [asdict(t) for t in trials]}
    (out / "faults.json").write_text(json.dumps(doc, indent=1))
    return doc


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", required=True, type=Path, help="a synthetic world (clap world generate)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--points", default="all", help="all, quick, or NAME@K,... (NAME alone: its first arrival)")
    parser.add_argument("--mode", default="batch", choices=("batch", "sync"), help="the labeler's API mode")
    parser.add_argument("--last", action="store_true", help="with --points all: also each point's last arrival")
    parser.add_argument("--until", default="report", help="the last stage of the refresh (report: every stage)")
    args = parser.parse_args(argv)
    doc = run(args.world, args.out, args.points, args.mode, args.last, args.until)
    print(f"{doc['survived']} of {doc['kill_points']} kill points survived; {doc['double_sent']} requests sent "
          f"twice; wrote {args.out / 'faults.json'}")
    raise SystemExit(0 if doc["survived"] == doc["kill_points"] else 1)


if __name__ == "__main__":
    main()
