"""The suite's fuzz properties, run longer and with fresh random cases.

Each property of tests/navsim/test_fuzz_reader.py, tests/labeling/test_fuzz_labeling.py and tests/refresh/test_fuzz_config.py runs with
``--examples`` cases drawn from a random seed (printed, so a run can be repeated with ``--seed``); the suite runs
the same properties with a few hundred fixed cases. Prints, per property, the cases run, what became of them
(ingested, quarantined, refused, ...), the seconds taken and the failure hypothesis found, if any (a failure stops
that property's run after shrinking the case); exits 1 if any property failed.

The process runs under a 6 GiB address-space limit: a case that makes CPython's unpickler allocate gigabytes (a memo
slot past the file, tests/navsim/test_fuzz_reader.py:memo_bomb) then fails with MemoryError instead of exhausting the
machine.

Usage: python -m benchmarks.fuzz [--examples 20000] [--seed N] [--only reader.mutated,config.random] [--quick]
"""

from __future__ import annotations

import argparse
import collections
import platform
import random
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

ADDRESS_SPACE = 6 * 2**30


def properties(work: Path) -> dict[str, tuple[object, Callable[[object], str]]]:
    """name -> (strategy, check returning the outcome's name)."""
    from clap.refresh.template import world_config
    from tests.refresh import test_fuzz_config as config
    from tests.labeling import test_fuzz_labeling as labeling
    from tests.navsim import test_fuzz_reader as reader

    log_root = work / "log"
    reader.prepare(log_root)
    config_path = work / "ops" / "refresh.yaml"
    config_path.parent.mkdir(parents=True)
    base = world_config(config.fake_world(work / "world"), config_path, quick=True)
    return {
        "reader.mutated": (reader.mutated_logs(), lambda case: reader.check_log(log_root, case)),
        "reader.hostile": (reader.hostile_pickles(), lambda case: reader.check_log(log_root, case)),
        "labeling.answers": (labeling.answers(), labeling.check_answer),
        "config.mutated": (config.mutated_configs(base), lambda doc: config.check_config(config_path, doc)),
        "config.random": (config.random_documents(), lambda doc: config.check_config(config_path, doc)),
    }


def run_property(strategy, check: Callable[[object], str], examples: int, seed: int) -> dict:
    from hypothesis import given
    from hypothesis import seed as hypothesis_seed

    from tests.fixtures.fuzz_values import fuzz_settings

    outcomes: collections.Counter[str] = collections.Counter()

    @hypothesis_seed(seed)
    @fuzz_settings(examples, derandomize=False)
    @given(case=strategy)
    def prop(case) -> None:
        outcomes[check(case)] += 1

    start = time.perf_counter()
    failure = None
    try:
        prop()
    except Exception as exc:  # the failing case, shrunk, and its error: the report of this property
        lines = [line for line in str(exc).splitlines() if line.strip()]
        failure = f"{type(exc).__name__}: " + " | ".join(lines[-6:])[:2000]
    return {"cases": sum(outcomes.values()), "outcomes": dict(outcomes), "seconds": time.perf_counter() - start,
            "failure": failure}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=20_000, help="cases per property")
    parser.add_argument("--seed", type=int, default=None, help="the random seed (default: a fresh one)")
    parser.add_argument("--only", default=None, help="comma-separated property names")
    parser.add_argument("--quick", action="store_true", help="20 cases per property: checks the wiring")
    args = parser.parse_args(argv)
    examples = 20 if args.quick else args.examples
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2**32)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = ADDRESS_SPACE if hard == resource.RLIM_INFINITY else min(ADDRESS_SPACE, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        with tempfile.TemporaryDirectory(prefix="clap-fuzz-") as work:
            props = properties(Path(work))
            names = args.only.split(",") if args.only else list(props)
            unknown = [n for n in names if n not in props]
            if unknown:
                parser.error(f"unknown properties {unknown}; expected some of {', '.join(props)}")
            print(f"fuzz: {examples} cases per property, seed {seed}, {platform.machine()} Python "
                  f"{platform.python_version()}, {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC", flush=True)
            failed = 0
            for name in names:
                strategy, check = props[name]
                result = run_property(strategy, check, examples, seed)
                shown = ", ".join(f"{k} {v}" for k, v in sorted(result["outcomes"].items()))
                print(f"{name}: {result['cases']} cases in {result['seconds']:.0f} s ({shown})", flush=True)
                if result["failure"]:
                    failed += 1
                    print(f"  FAILED: {result['failure']}", flush=True)
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    print("no failures" if not failed else f"{failed} propert{'y' if failed == 1 else 'ies'} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
