"""Ingestion throughput against plain unpickling of the same files, and peak memory.

Generates a NAVSIM-format log set (default 100 logs x 1,000 frames = 100,000
frames; every camera file is a hard link to a tiny JPEG), then measures in one
run, each phase in its own subprocess so that its peak RSS is its own:

  raw      plain pickle.load of every log file (what any reader pays)
  raw_nogc the same with the cyclic GC paused, as the reader does: shows how
           much of the difference comes from that alone
  parse    clap.navsim.ingest.ingest_log per log: unpickle, validate, existence
           checks, poses, windows, routes, Arrow tables
  library  the whole library pipeline: fingerprints, parse, staged shards,
           streaming Delta commit of the four tables
  library_fifth  the same on the first fifth of the logs: its peak RSS beside
           library's shows whether memory grows with the split or stays per log
  flow     the Prefect flow (ephemeral server start included), same work
  flow_rerun  the flow run a second time in the same process on unchanged logs:
           every log task Cached, nothing committed (time of the second run only)

Usage: python -m benchmarks.ingest [--logs 100] [--frames 1000] [--out DIR] [--repeat 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PHASES = ("raw", "raw_nogc", "parse", "library_fifth", "library", "flow", "flow_rerun")


def generate(root: Path, n_logs: int, n_frames: int) -> None:
    from clap.navsim.sample import arc_poses, drive
    from clap.navsim.writer import tiny_jpeg, write_camera_files, write_log

    root.mkdir(parents=True, exist_ok=True)
    for k in range(n_logs):
        # one source JPEG per log: ext4 allows about 65,000 links to one inode
        jpeg_path = root / f"source-{k}.jpg"
        jpeg_path.write_bytes(tiny_jpeg(seed=k))
        name = f"2021.{k // 28 + 1:02d}.{k % 28 + 1:02d}.10.00.00_veh-{k:03d}_00000_{n_frames:05d}"
        poses = arc_poses(n_frames, (1000.0 * k, 500.0, 0.1 * k), 8.0, 0.02 * ((k % 5) - 2))
        frames = drive(name, poses, 8.0, roadblock_ids=(f"rb{k % 7}",))
        write_log(root, "trainval", name, frames)
        for frame in frames:
            write_camera_files(root, "trainval", frame, b"", link_to=jpeg_path)


def phase(name: str, root: Path, work: Path) -> dict:
    """Run one phase in this process and report seconds, frames and peak RSS."""
    import resource

    logs = sorted((root / "navsim_logs" / "trainval").glob("*.pkl"))
    t0 = time.perf_counter()
    frames = 0
    if name == "raw":
        import pickle

        for path in logs:
            with open(path, "rb") as fh:
                frames += len(pickle.load(fh))
    elif name == "raw_nogc":
        import pickle

        from clap.gcpause import gc_paused

        for path in logs:
            with open(path, "rb") as fh, gc_paused():
                frames += len(pickle.load(fh))
    elif name == "parse":
        from clap.navsim.ingest import ingest_log
        from clap.navsim.roadblocks import make_strategy
        from clap.navsim.settings import IngestSettings

        settings, strategy = IngestSettings(split="trainval"), make_strategy("navsim-route")
        for path in logs:
            frames += ingest_log(path, root, settings, strategy).frames.num_rows
    elif name in ("library", "library_fifth"):
        from clap.catalog import Catalog
        from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
        from clap.navsim.discover import discover_logs
        from clap.navsim.roadblocks import make_strategy
        from clap.navsim.settings import IngestSettings

        settings, strategy = IngestSettings(split="trainval"), make_strategy("navsim-route")
        catalog = Catalog(work / f"catalog-{name}")
        refs = discover_logs(root, "trainval")
        if name == "library_fifth":
            refs = refs[: max(1, len(refs) // 5)]
        staged = [stage_log(catalog, ref, settings, strategy) for ref in refs]
        result = commit_ingest(catalog, staged, settings, ingest_config_hash(settings, strategy), "bench", str(root))
        frames = result.n_frames
    elif name in ("flow", "flow_rerun"):
        os.environ.update(PREFECT_HOME=str(work / "prefect"), DO_NOT_TRACK="1",
                          PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_LOGGING_LEVEL="WARNING",
                          PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="180")
        from clap.navsim.settings import IngestSettings
        from flows.ingest import ingest_flow

        def go():
            return ingest_flow(str(root), IngestSettings(split="trainval"), str(work / f"catalog-{name}"),
                               show_progress=False)

        if name == "flow_rerun":
            go()
            t0 = time.perf_counter()
            run = go()
            assert run.cached == len(logs) and not run.commit.written, "the rerun was not a no-op"
        else:
            run = go()
        frames = run.commit.n_frames
    seconds = time.perf_counter() - t0
    return {"phase": name, "seconds": seconds, "frames": frames,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_phase(name: str, root: Path, work: Path) -> dict:
    if name != "raw":  # a fresh catalog each time: a rerun must not hit the idempotent no-op
        shutil.rmtree(work / f"catalog-{name}", ignore_errors=True)
        shutil.rmtree(work / "prefect", ignore_errors=True)
    out = subprocess.run([sys.executable, "-m", "benchmarks.ingest", "--phase", name, "--out", str(root), "--work",
                          str(work)], capture_output=True, text=True, check=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="3 logs x 60 frames, once: checks the benchmark runs")
    parser.add_argument("--logs", type=int, default=100)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=None, help="log set folder (kept if given)")
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--phase", choices=PHASES)
    parser.add_argument("--phases", default=",".join(PHASES), help="comma-separated subset to run")
    args = parser.parse_args(argv)
    if args.quick:
        args.logs, args.frames, args.repeat = 3, 60, 1

    if args.phase:
        print(json.dumps(phase(args.phase, args.out, args.work)))
        return

    root = args.out or Path(tempfile.mkdtemp(prefix="clap-bench-navsim-"))
    work = args.work or Path(tempfile.mkdtemp(prefix="clap-bench-work-"))
    if not (root / "navsim_logs").exists():
        t0 = time.perf_counter()
        generate(root, args.logs, args.frames)
        print(f"generated {args.logs} x {args.frames} frames in {time.perf_counter() - t0:.1f} s under {root}")
    size = sum(p.stat().st_size for p in (root / "navsim_logs").rglob("*.pkl")) / 2**20
    run_phase("raw", root, work)  # warm the page cache

    phases = [p for p in args.phases.split(",") if p]
    unknown = set(phases) - set(PHASES)
    if unknown or "raw" not in phases:
        parser.error(f"--phases must include raw and name only {PHASES}; got {sorted(unknown)}")
    results = {name: [] for name in phases}
    for _ in range(args.repeat):  # interleaved, so drift on a shared machine hits every phase alike
        for name in phases:
            results[name].append(run_phase(name, root, work))
    best = {name: min(rs, key=lambda r: r["seconds"]) for name, rs in results.items()}
    raw = best["raw"]["seconds"]
    print(f"\n{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}; {best['raw']['frames']:,} frames in {size:.0f} MiB of pickles; "
          f"best of {args.repeat}")
    print("| phase | seconds | frames/s | x raw unpickle | peak RSS MiB |")
    print("|---|---|---|---|---|")
    for name in phases:
        r = best[name]
        print(f"| {name} | {r['seconds']:.2f} | {r['frames'] / r['seconds']:,.0f} | {r['seconds'] / raw:.2f} | {r['peak_rss_mb']:.0f} |")


if __name__ == "__main__":
    main()
