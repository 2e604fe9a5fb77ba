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

    from clap.planner.qwen_settings import QwenPlannerSettings

    settings = QwenPlannerSettings()
    sizes = {k: v for k, v in (("front_hw", parse_size(front_size, "--front-size")),
                               ("side_hw", parse_size(side_size, "--side-size"))) if v is not None}
    template = dataclasses.replace(settings.template, **sizes)
    return dataclasses.replace(settings, template=template, **({} if epochs is None else {"epochs": epochs}))


def check_backbone(backbone: str, model_dir: Path | None) -> str | None:
    """The VLM folder for ``backbone``, checked; None for the reference planner (which takes none)."""
    from clap.planner.loading import check_kind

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


def prompts_record(path: Path | None, *, methods: str | None = None, seeds: int | None = None,
                   protocol: str | None = None, eval_views: str | None = None, **settings):
    """The prompts section a run trains with: a file's (``--settings``: a refresh.yaml, or any YAML with a
    ``prompts:`` section), or the defaults, with the command line's flags over it; checked as a refresh checks it."""
    import dataclasses

    from clap.refresh.config import Prompts, check_prompts, load_prompts_section
    from clap.refresh.records import ConfigError, convert

    record = load_prompts_section(path) if path is not None else Prompts()
    changes: dict = {}
    if methods is not None:
        changes["methods"] = tuple(m.strip() for m in methods.split(",") if m.strip())
    if seeds is not None:
        changes["seeds"] = seeds
    if protocol is not None:
        changes["protocol"] = convert(_protocol_type(), protocol, "--protocol")
    if eval_views is not None:
        changes["eval_views"] = tuple(v.strip() for v in eval_views.split(",") if v.strip())
    given = {k: v for k, v in settings.items() if v is not None}
    if given:
        try:
            changes["settings"] = dataclasses.replace(record.settings, **given)
        except (ClapError, ValueError) as exc:
            raise ConfigError(f"{', '.join('--' + k.replace('_', '-') for k in given)}: {exc}") from None
    return check_prompts(dataclasses.replace(record, **changes), "prompts")


def _protocol_type():
    from typing import get_type_hints

    from clap.refresh.config import Prompts

    return get_type_hints(Prompts)["protocol"]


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


def condition_list(text: str, option: str = "--conditions", allow_none: bool = False) -> tuple[str, ...]:
    """Conditions from a comma-separated flag, each known and named once; ``none`` is no condition where allowed."""
    from clap.conditions import CONDITIONS

    if allow_none and text.strip().lower() == "none":
        return ()
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    if not names or len(set(names)) != len(names) or any(c not in CONDITIONS for c in names):
        raise ClapError(f"{option} {text!r}: expected some of {', '.join(CONDITIONS)} (each once)"
                        + (", or none" if allow_none else ""))
    return names
