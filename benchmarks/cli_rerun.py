"""A command whose work is all cached, with and without the shared Prefect server (issue 18).

`clap ingest` on the NAVSIM sample's three logs, each run a fresh process as a user's would be, in a fresh
PREFECT_HOME and catalog:
1. Prefect's ephemeral API (CLAP_PREFECT_SERVER=ephemeral): the first run, then two reruns with nothing new;
2. the shared server (the default): the first run, which starts it, then two reruns that find it again.
A rerun reads every log's digest, finds each shard in the cache and commits nothing. Goal: a no-op rerun within 5 s.

Usage: python -m benchmarks.cli_rerun [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path


def timed(args: list[str], env: dict[str, str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "clap_cli.main", *args], env=env, capture_output=True, text=True)
    took = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"clap {' '.join(args)} failed: {done.stderr.strip() or done.stdout.strip()}")
    return took, done.stdout


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    from clap.navsim.sample import write_sample

    root = Path(tempfile.mkdtemp(prefix="clap-bench-rerun-"))
    sample = write_sample(root / "navsim")
    base = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "CLAP_PREFECT_SERVER")}
    base.update(DO_NOT_TRACK="1", PREFECT_SERVER_ANALYTICS_ENABLED="false")
    result: dict = {"date": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC", "machine": platform.node(),
                    "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "load_average": os.getloadavg()}
    for mode in ("ephemeral", "reuse"):
        env = {**base, "PREFECT_HOME": str(root / f"home-{mode}"), "CLAP_PREFECT_SERVER": mode}
        ingest = ["ingest", "--navsim-root", str(sample.root), "--split", sample.split, "--roadblocks",
                  str(sample.geofence), "--catalog", str(root / f"catalog-{mode}")]
        runs = []
        try:
            for k in range(3):
                took, stdout = timed(ingest, env)
                if k and "3 cached" not in stdout:
                    raise SystemExit(f"rerun {k} of the {mode} mode was not a cached no-op: {stdout}")
                runs.append(took)
                print(f"{mode}: run {k + 1} {took:.1f} s", flush=True)
        finally:
            if mode == "reuse":
                subprocess.run([sys.executable, "-m", "clap_cli.main", "server", "stop"], env=env, capture_output=True)
        result[mode] = {"first_s": runs[0], "reruns_s": runs[1:]}
    eph, reuse = result["ephemeral"], result["reuse"]
    result["rerun_reuse_vs_ephemeral"] = min(reuse["reruns_s"]) / min(eph["reruns_s"])
    result["rerun_reuse_vs_first_ephemeral"] = min(reuse["reruns_s"]) / eph["first_s"]
    print(json.dumps(result, indent=1))
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
