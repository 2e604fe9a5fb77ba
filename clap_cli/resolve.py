"""Flags to records: the planner a command runs, the VLM's settings, method lists, seeds and run settings, each
checked with a one-line error naming the flag."""

from __future__ import annotations

from pathlib import Path

from clap.catalog import Catalog
from clap.errors import ClapError

def world_files(world: Path) -> tuple[str, str]:
    geofence, oracle = world / "maps" / "roadblocks.geojson", world / "oracle" / "labels.parquet"
    for path in (geofence, oracle):
        if not path.exists():
            raise ClapError(f"{path} does not exist; --world must be a folder written by `clap world generate`")
    return str(geofence), str(oracle)



def parse_size(text: str | None, option: str) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ClapError(f"{option} must be HxW in pixels, e.g. 224x448, not {text!r}") from None
    return h, w


def vlm_settings(front_size: str | None, side_size: str | None, epochs: int | None = None):
    """The VLM planner's settings with the sizes and decoder epochs the command line gives."""
    import dataclasses

    from clap.planner.qwen_planner import QwenPlannerSettings

    settings = QwenPlannerSettings()
    sizes = {k: v for k, v in (("front_hw", parse_size(front_size, "--front-size")),
                               ("side_hw", parse_size(side_size, "--side-size"))) if v is not None}
    template = dataclasses.replace(settings.template, **sizes)
    return dataclasses.replace(settings, template=template, **({} if epochs is None else {"epochs": epochs}))


def check_backbone(backbone: str, model_dir: Path | None) -> str | None:
    """The VLM folder for ``backbone``, checked; None for the reference planner (which takes none)."""
    from clap.planner.factory import check_kind

    check_kind(backbone)
    if backbone == "reference":
        if model_dir is not None:
            raise ClapError("--model-dir is for a VLM backbone (--backbone qwen2_5_vl or qwen3_vl); the reference "
                            "planner is trained here")
        return None
    if model_dir is None:
        raise ClapError(f"--backbone {backbone} reads a frozen VLM from a local folder: pass --model-dir")
    from clap.planner.qwen_planner import check_model_dir

    return str(check_model_dir(model_dir, backbone))


def vlm_only(folder: str | None, **options) -> None:
    """Refuse options that only a VLM backbone reads when the reference planner is asked for."""
    given = [name for name, value in options.items() if value is not None]
    if folder is None and given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise ClapError(f"{flags}: for a VLM backbone (--backbone qwen2_5_vl or qwen3_vl), not the reference planner")


def planner_of(catalog: str, backbone_hash: str | None, backbone: str | None, model_dir: Path | None):
    """The planner a command runs: the newest (of ``backbone``, or with ``backbone_hash``), its VLM read from
    ``model_dir`` when given (the load checks it holds the same weights)."""
    import dataclasses

    from clap.planner.artifacts import latest_planner

    ref = latest_planner(Catalog(catalog), backbone_hash, backbone)
    if model_dir is not None:
        if ref.kind == "reference":
            raise ClapError(f"planner {ref.backbone_hash} is the reference planner: it has no --model-dir")
        from clap.planner.qwen_planner import check_model_dir

        ref = dataclasses.replace(ref, model_dir=str(check_model_dir(model_dir, ref.kind)))
    return ref

def method_list(text: str) -> tuple[str, ...]:
    from clap.methods.registry import parse_methods

    return parse_methods(text)


def seed_list(n: int) -> tuple[int, ...]:
    if n < 1:
        raise ClapError("--seeds must be at least 1")
    return tuple(range(n))


def run_settings(path: Path | None, **flags):
    """ClapSettings from a YAML file (if any) and the command line's flags, each checked with a one-line error."""
    import yaml

    from clap.methods.settings import settings_from_dict

    settings = settings_from_dict({})
    if path is not None:
        if not path.is_file():
            raise ClapError(f"--settings {path} is not a file")
        values = yaml.safe_load(path.read_text()) or {}
        if not isinstance(values, dict):
            raise ClapError(f"{path}: expected a mapping of setting names to values")
        try:
            settings = settings_from_dict(values)
        except ClapError as exc:
            raise ClapError(f"{path}: {exc}") from None
    return settings_from_dict({k: v for k, v in flags.items() if v is not None}, settings)



def label_partition_version(catalog: str, *sources: str | None) -> int | None:
    """The partition version holding the newest rows of every non-oracle source named."""
    versions = []
    for source in {s for s in sources if s and s != "oracle"}:
        commit = Catalog(catalog).latest_commit_for("partition", {"source": source})
        if commit is None:
            raise ClapError(f"the catalog at {catalog} has no partition of source {source!r}; run "
                            f"`clap label --labeler {source}` and `clap partition build --labels {source}` first")
        versions.append(commit.version)
    return max(versions) if versions else None
