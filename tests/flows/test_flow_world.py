"""The world flow's cache: a world folder deleted after it was generated is generated again, never taken from an
earlier run's cached result (whose key was computed before that run's folder had a marker)."""

from __future__ import annotations

import shutil

import pytest

from clap.sim.presets import preset

pytestmark = pytest.mark.slow


def test_a_deleted_world_is_generated_again_and_an_unchanged_one_is_reused(prefect_harness, tmp_path):
    from flows.world import world_flow

    out = tmp_path / "world"
    first = world_flow(preset("tiny"), 5, str(out))
    marker = (out / "world.json").stat().st_mtime_ns
    assert world_flow(preset("tiny"), 5, str(out)) == first
    assert (out / "world.json").stat().st_mtime_ns == marker  # reused, not rewritten
    shutil.rmtree(out)
    again = world_flow(preset("tiny"), 5, str(out))
    assert again == first and (out / "navsim_logs" / "pretrain").is_dir() and (out / "world.json").exists()
