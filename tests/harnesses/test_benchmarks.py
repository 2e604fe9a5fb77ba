"""Every benchmark runs in its --quick mode, so none can rot between the sessions that measure with it."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.slow


def test_prefix_cache(capsys):
    from benchmarks.prefix_cache import main

    main(["--quick"])
    out = capsys.readouterr().out
    assert "stage 2, prefix + P_A cached" in out and "Batched vs sequential" in out


def test_backbones(capsys):
    from benchmarks.backbones import main

    main(["--quick"])
    out = capsys.readouterr().out
    for name in ("reference", "qwen2_5_vl", "qwen3_vl"):
        assert f"| {name}" in out


def test_vlm_gpu_in_its_cpu_mode(capsys, tmp_path):
    import json

    from benchmarks.vlm_gpu import main

    main(["--quick", "--out", str(tmp_path / "vlm.json")])
    doc = json.loads((tmp_path / "vlm.json").read_text())
    assert set(doc["roadblock_s"]) == {"stage1_uncached", "stage1_cached", "stage2_uncached", "stage2_cached"}
    assert "stage 2, prefix cached" in capsys.readouterr().out


def test_world_planner(capsys, tmp_path):
    from benchmarks.world_planner import main

    main(["--quick", "--out", str(tmp_path)])
    assert "whole chain above" in capsys.readouterr().out


def test_ingest(capsys):
    from benchmarks.ingest import main

    # the phases it checks: each flow phase starts a Prefect server of its own in a subprocess (seconds)
    main(["--quick", "--phases", "raw,library,flow_rerun"])
    out = capsys.readouterr().out
    assert "| flow_rerun |" in out and "| library |" in out


@pytest.mark.usefixtures("prefect_harness")
def test_clap_table(capsys):
    from benchmarks.clap_table import main

    main(["--quick", "--methods", "frozen,clap,clap_gated"])
    out = capsys.readouterr().out
    assert "| clap |" in out and "per-frame rule" in out


@pytest.mark.usefixtures("prefect_harness")
def test_worlds_table(capsys):
    from benchmarks.worlds_table import main

    main(["--quick", "--methods", "clap,lora", "--target-method", "clap"])  # the adapter through the product's own flow, on two worlds
    out = capsys.readouterr().out
    assert "world 1: planner" in out and "world 2: planner" in out
    assert "| clap |" in out and "| lora |" in out and "| every weight fine-tuned" in out
    assert "| 1 | clap |" in out and "targets for clap:" in out and "no more collisions than frozen" in out


@pytest.mark.usefixtures("prefect_harness")
def test_partition_pipeline(capsys):
    from benchmarks.partition_pipeline import main

    main(["--quick", "--methods", "clap"])
    out = capsys.readouterr().out
    assert "per 1,000 routes sent" in out and "| kinematic |" in out and "| claude |" in out
    assert "| clap | kinematic |" in out and "| clap | claude |" in out


def test_v2x(capsys):
    from benchmarks.v2x import main

    doc = main(["--quick"])  # the service as its own process, simulated vehicles on loopback
    out = capsys.readouterr().out
    assert "| lookup |" in out and "| revalidate |" in out and "| upload |" in out and "goal: no error" in out
    assert all(e["requests"] > 0 and e["errors"] == 0 for e in doc["endpoints"].values()), doc["endpoints"]
