"""``clap world generate|render-weather``: the synthetic NAVSIM-format world."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from clap_cli.console import cli_errors, out
from clap_cli.resolve import condition_list

app = typer.Typer(help="The synthetic NAVSIM-format world.", no_args_is_help=True)


@app.command("generate")
@cli_errors
def world_generate(preset_name: str = typer.Option("demo", "--preset", help="tiny, intro, demo or bench."),
                   seed: int = typer.Option(0, "--seed"), out_dir: Path = typer.Option(..., "--out"),
                   width: Optional[int] = typer.Option(None, "--width", help="Image width (default: the preset's)."),
                   height: Optional[int] = typer.Option(None, "--height"),
                   weather: str = typer.Option("", "--weather", help="Also render the world's own weather for "
                                               "trainval and test, comma-separated: rain, dusk.")) -> None:
    """Write a world: navsim_logs/, sensor_blobs/ (images and lidar), maps/roadblocks.geojson, oracle/labels.parquet,
    world.json."""
    import time

    from clap.sim.ensure import record_world
    from clap.sim.presets import preset
    from clap.sim.world import generate_world

    t0 = time.perf_counter()
    chosen = preset(preset_name, width, height)
    summary = generate_world(chosen, seed, out_dir, weather=condition_list(weather, "--weather") if weather.strip() else ())
    record_world(summary, chosen)  # the preset and seed that `clap world render-weather` simulates again
    frames = ", ".join(f"{k} {v:,}" for k, v in summary.frames.items())
    out.print(f"world {preset_name} seed {seed} in {time.perf_counter() - t0:.1f} s under {summary.root}: {frames} frames")
    share = ", ".join(f"{k} {v:.1%}" for k, v in summary.challenging_share.items())
    out.print(f"challenging frames in pretrain by scenario: {share}")


def _splits(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


@app.command("render-weather")
@cli_errors
def world_render_weather(world: Path = typer.Option(..., "--world", help="A folder written by `clap world generate`."),
                         conditions: str = typer.Option("rain,dusk", "--conditions", help="Comma-separated: rain, "
                                                        "dusk."),
                         splits: str = typer.Option("trainval,test", "--splits",
                                                    help="Comma-separated splits.")) -> None:
    """Render the world's own rain and dusk beside its images (<CAM>/<token>_<condition>.jpg); a rerun writes only
    what is missing or stale."""
    import time

    from clap.sim.weather import render_weather

    t0 = time.perf_counter()
    summary = render_weather(world, condition_list(conditions), _splits(splits))
    frames = ", ".join(f"{k} {v:,}" for k, v in summary.frames.items())
    current = f"; already current: {', '.join(summary.current)}" if summary.current else ""
    out.print(f"weather {', '.join(summary.conditions)} under {summary.root}: {summary.written:,} images written in "
              f"{time.perf_counter() - t0:.1f} s ({frames} frames){current}")
