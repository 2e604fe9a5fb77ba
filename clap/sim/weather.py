"""Render the world's own rain and dusk into an existing world folder, beside the recorded images.

The world is simulated again from the preset and seed its world.json records (clap/sim/ensure.py), every log
checked against its pickle, and each frame drawn under the condition's look (clap/sim/atmosphere.py) into
``<split>/<log>/<CAM>/<token>_<condition>.jpg``. The folder's weather marker (clap/sim/weather_marker.py) makes a
rerun write nothing once a condition and split are complete for this world and this code, and makes a rerun after
an interruption finish only what is missing.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path

from clap.errors import ClapError, InputFormatError
from clap.navsim import CAMERAS
from clap.navsim.reader import load_log_pickle
from clap.progress import progress
from clap.sim import weather_marker
from clap.sim.atmosphere import CONDITIONS
from clap.sim.ensure import MARKER as WORLD_MARKER
from clap.sim.presets import WorldPreset
from clap.sim.weather_marker import DONE, STARTED, WeatherKey, pair
from clap.sim.world import (SPLITS, WEATHER_SPLITS, _world, check_conditions, plan_logs, render_log_weather,
                            weather_code, weather_path)


@dataclass(frozen=True, slots=True)
class WeatherSummary:
    root: Path
    conditions: tuple[str, ...]
    splits: tuple[str, ...]
    written: int  # image files written by this call
    frames: dict[str, int]  # "<condition>/<split>" -> frames that condition now has there
    current: tuple[str, ...]  # pairs that were already complete and current (nothing to do)


def world_of(root: Path) -> tuple[WorldPreset, int]:
    """The preset and seed a world folder was generated from, as its world.json records them."""
    path = root / WORLD_MARKER
    if not path.exists():
        raise ClapError(f"{root} has no {WORLD_MARKER}: weather is rendered into a world that `clap world generate` "
                        "or the demo flow wrote, which records its preset and seed there")
    try:
        data = json.loads(path.read_text())
        raw = data["preset"]
        names = {f.name for f in fields(WorldPreset)}
        preset = WorldPreset(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items() if k in names})
        return preset, int(data["seed"])
    except (ValueError, KeyError, TypeError) as e:
        raise ClapError(f"{path} does not record a preset and seed ({e})") from None


def _complete(root: Path, split: str, condition: str, logs: list[str]) -> tuple[bool, int]:
    """Whether every camera of every frame of ``logs`` has its ``condition`` image, and the frame count."""
    complete, frames = True, 0
    base = root / "sensor_blobs" / split
    for log in logs:
        pkl = root / "navsim_logs" / split / f"{log}.pkl"
        if not pkl.exists():
            raise ClapError(f"{pkl} does not exist: the world under {root} is not the one its {WORLD_MARKER} names")
        try:  # a user's folder: its pickle may hold only containers and numpy arrays, as ingestion reads it
            recorded = load_log_pickle(pkl)
        except InputFormatError as exc:
            raise InputFormatError(f"{pkl}: {exc}") from None
        frames += len(recorded)
        if complete:
            complete = all((base / weather_path(f["cams"][cam]["data_path"], condition)).exists()
                           for f in recorded for cam in CAMERAS)
    return complete, frames


def render_weather(world_root: str | Path, conditions: tuple[str, ...] = CONDITIONS,
                   splits: tuple[str, ...] = WEATHER_SPLITS, workers: int | None = None,
                   show_progress: bool | None = None) -> WeatherSummary:
    """Write the ``conditions`` images of every frame of ``splits``; returns what was written and what was current."""
    root = Path(world_root).resolve()
    conditions, splits = check_conditions(conditions), tuple(splits)
    unknown = [s for s in splits if s not in SPLITS]
    if unknown:
        raise ClapError(f"unknown split {unknown[0]!r}; expected some of {', '.join(SPLITS)}")
    preset, seed = world_of(root)
    key = WeatherKey.of(preset, seed, weather_code())
    pairs = weather_marker.read(root, key)
    plans = [p for p in plan_logs(preset, seed, _world(preset, seed)) if p.split in splits]
    frames: dict[str, int] = {}
    current: list[str] = []
    overwrite: dict[str, set[str]] = {}  # split -> conditions whose images on disk are not known to be current
    todo: dict[str, set[str]] = {}  # split -> conditions to render (missing files at least)
    for split in splits:
        logs = [p.log_name for p in plans if p.split == split]
        for condition in conditions:
            name = pair(condition, split)
            complete, frames[name] = _complete(root, split, condition, logs)
            state = pairs.get(name)
            if state == DONE and complete:
                current.append(name)
                continue
            todo.setdefault(split, set()).add(condition)
            if state not in (DONE, STARTED):  # drawn by other code, for another world, or never: draw it all
                overwrite.setdefault(split, set()).add(condition)
                pairs[name] = STARTED
    written = 0
    if todo:
        weather_marker.write(root, key, pairs)  # before any file: what this code writes from here on is current
        jobs = [p for p in plans if p.split in todo]
        args = ([preset] * len(jobs), [seed] * len(jobs), jobs, [str(root)] * len(jobs),
                [tuple(c for c in conditions if c in todo[p.split]) for p in jobs],
                [tuple(c for c in conditions if c in overwrite.get(p.split, ())) for p in jobs])
        workers = workers or min(2, os.cpu_count() or 1)
        with progress(f"weather {', '.join(conditions)}", len(jobs), show_progress) as advance:
            if workers == 1:
                for job in zip(*args):
                    written += render_log_weather(*job)
                    advance()
            else:
                with ProcessPoolExecutor(workers) as pool:
                    for n in pool.map(render_log_weather, *args):
                        written += n
                        advance()
        for split, conds in todo.items():
            for condition in conds:
                pairs[pair(condition, split)] = DONE
        weather_marker.write(root, key, pairs)
    return WeatherSummary(root, conditions, splits, written, frames, tuple(current))
