"""`clap augment` and `clap augment export` through Prefect and the command line: the classical editor on one
roadblock of the tiny world; a rerun edits nothing and commits nothing."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from clap.augment.store import current_rows
from clap.catalog import Catalog
from clap.partition.oracle import write_oracle_partition
from clap.sim.catalog import ingest_world

pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]


@pytest.fixture(scope="module")
def catalog(tiny_world, tmp_path_factory):
    cat = ingest_world(tiny_world, Catalog(tmp_path_factory.mktemp("flow-augment")), "tests")
    write_oracle_partition(cat, tiny_world / "oracle" / "labels.parquet", "tests")
    return cat


def _augment(root: str, *extra: str):
    from clap_cli.main import app

    result = CliRunner().invoke(app, ["augment", "--catalog", root, "--conditions", "rain", "--splits", "trainval",
                                      "--roadblocks", "main-001-construction", *extra])
    assert result.exit_code == 0, result.output
    return result.output


def test_augment_then_rerun_then_export(catalog, tmp_path):
    root = str(catalog.root)
    first = _augment(root)
    n = int(re.search(r"([\d,]+) frame edits, ([\d,]+) edited", first).group(2).replace(",", ""))
    assert n > 0 and " 0 cached" in first
    rows = current_rows(catalog)
    assert len(rows) == n and set(rows.condition) == {"rain"} and set(rows.editor) == {"classical"}
    # how often the gate keeps the classical editor's edits is tests/augment/test_augment_classical.py's business; here: both
    # outcomes are recorded whole
    assert (rows.status == "kept").any()
    assert (rows[rows.status == "rejected"].gate_reason != "").all() and (rows[rows.status == "kept"].gate_reason == "").all()
    version = catalog.version("augmented_frames")
    again = _augment(root)
    assert f"{n:,} frame edits, 0 edited" in again and "(unchanged)" in again
    assert catalog.version("augmented_frames") == version
    from clap_cli.main import app

    out = tmp_path / "export"
    result = CliRunner().invoke(app, ["augment", "export", "--catalog", root, "--condition", "rain",
                                      "--split", "trainval", "--out", str(out)])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "augmentation_manifest.json").read_text())
    assert manifest["counts"]["edited"] == int((rows.status == "kept").sum())
    assert (out / "navsim_logs" / "trainval").is_dir() and any((out / "sensor_blobs" / "trainval").iterdir())
    bad = CliRunner().invoke(app, ["augment", "--catalog", root, "--editor", "qwen"])
    assert bad.exit_code != 0 and "--model-dir" in bad.output
