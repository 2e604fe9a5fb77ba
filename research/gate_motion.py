"""The geometry gate's motion check, two ways, on development worlds' cameras (never the report worlds): how many
honest classical edits each keeps and how many moved or altered pictures each lets through, and what each costs
next to the editor.

- ``orb``: ORB features matched within a window, every image upscaled or halved to a 768-px working size (the
  gate before issue 29);
- ``tracked``: corners tracked at every size (a camera halved to under 1,536 px, a render upscaled twice);
- ``product``: the shipped gate (corners tracked on images shorter than ``track_below_px``, ORB on cameras).

For each camera of a few random frames per world: four honest edits (rain and dusk, two presets each) and eight
attacks (an 8 px shift, a 3% zoom, a 2 degree turn of the image, a camera turned 1 degree right and down, a keystone
of 6% on a render and 4% on a camera, the busiest tile blanked or covered by a box, a flat grey image). Only the
passes are counted; the gate's own tests pin each attack's reason.

Usage: python -m research.gate_motion [--worlds intro:128x72:0:20,demo:128x72:3:20,tiny:64x36:0:10]
       (preset:WIDTHxHEIGHT:seed:frames, comma-separated)
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from datetime import UTC, datetime

import cv2
import numpy as np

from clap.augment.classical import ClassicalEditor
from clap.augment.geometry_gate import (
    GeometryGateSettings,
    check_against,
    reference,
    source_tile_edges,
)
from clap.augment.presets import draw_preset
from clap.sim.presets import preset
from clap.sim.render import rig
from clap.sim.world import _world, frame_cameras, plan_logs


def _warp(image: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    if matrix.shape == (2, 3):
        return cv2.warpAffine(image, matrix, (w, h), borderMode=cv2.BORDER_REPLICATE)
    return cv2.warpPerspective(image, matrix, (w, h), borderMode=cv2.BORDER_REPLICATE)


def attacks(image: np.ndarray) -> dict[str, np.ndarray]:
    """Edits no gate may keep, by name."""
    h, w = image.shape[:2]
    centre = (w / 2, h / 2)
    K = rig(("CAM_F0",), w, h)[0].K
    a = np.radians(1.0)
    turn = (np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]))
    pull = (0.04 if w >= 1920 else 0.06) * w
    keystone = cv2.getPerspectiveTransform(np.float32([[0, 0], [w, 0], [w, h], [0, h]]),
                                           np.float32([[pull, 0], [w - pull, 0], [w, h], [0, h]]))
    counts = source_tile_edges(image)
    ty, tx = np.unravel_index(int(counts.argmax()), counts.shape)
    rows, cols = counts.shape
    region = (slice(int(max(0, (ty - 0.25) * h / rows)), int(min(h, (ty + 1.25) * h / rows))),
              slice(int(max(0, (tx - 0.25) * w / cols)), int(min(w, (tx + 1.25) * w / cols))))
    blank, box = image.copy(), image.copy()
    blank[region] = np.array(cv2.mean(image[region])[:3]).round().astype(np.uint8)
    box[region] = (40, 40, 170)
    return {"shift 8 px": _warp(image, np.float32([[1, 0, 8], [0, 1, 0]])),
            "zoom 3%": _warp(image, cv2.getRotationMatrix2D(centre, 0.0, 1.03)),
            "rotate 2 deg": _warp(image, cv2.getRotationMatrix2D(centre, 2.0, 1.0)),
            "camera turned 1 deg": _warp(image, K @ turn @ np.linalg.inv(K)),
            "keystone": _warp(image, keystone), "blanked tile": blank, "pasted box": box,
            "flat grey": np.full_like(image, 128)}


def orb_everywhere(settings: GeometryGateSettings, width: int, height: int) -> GeometryGateSettings:
    """The gate before issue 29 on an image this size: ORB at every size, a render upscaled to 768 px."""
    long_side = max(width, height)
    upscale = settings.work_long_side // long_side if long_side < settings.work_long_side else 1
    return replace(settings, track_below_px=0, upscale=max(1, upscale))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--worlds", default="intro:128x72:0:20,demo:128x72:3:20,tiny:64x36:0:10")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    editor = ClassicalEditor()
    product = GeometryGateSettings()
    results = []
    for spec in args.worlds.split(","):
        name, size, seed, n_frames = spec.split(":")
        width, height = map(int, size.split("x"))
        seed = int(seed)
        world_preset = preset(name, width, height)
        plans = plan_logs(world_preset, seed, _world(world_preset, seed))
        rng = np.random.default_rng(0)
        ways = {"orb": orb_everywhere(product, width, height), "tracked": replace(product, track_below_px=1 << 30),
                "product": product}
        kept = {w: 0 for w in ways}
        passed = {w: {} for w in ways}
        gate_s = {w: 0.0 for w in ways}
        edit_s, n_honest = 0.0, 0
        for _ in range(int(n_frames)):
            log = int(rng.integers(len(plans)))
            frame = int(rng.integers(8))
            for camera, image in frame_cameras(world_preset, seed, plans[log], frame).items():
                t0 = time.perf_counter()
                honest = []
                for condition in ("rain", "dusk"):
                    for attempt in (0, 1):
                        p = draw_preset(condition, f"{log}-{frame}-{camera}", seed, attempt)
                        honest.append(editor.edit([image], p, p.image_seeds(1))[0])
                edit_s += time.perf_counter() - t0
                n_honest += len(honest)
                bad = attacks(image)
                for way, settings in ways.items():
                    t0 = time.perf_counter()
                    ref = reference(image, settings)
                    kept[way] += sum(check_against(ref, e, settings).passed for e in honest)
                    gate_s[way] += time.perf_counter() - t0
                    for attack, e in bad.items():
                        passed[way][attack] = passed[way].get(attack, 0) + int(check_against(ref, e, settings).passed)
        row = {"world": spec, "honest_edits": n_honest, "attack_edits_each": n_honest // 4,
               **{f"{w}_kept": kept[w] for w in ways}, **{f"{w}_attacks_passed": passed[w] for w in ways},
               **{f"{w}_gate_vs_editor": gate_s[w] / edit_s for w in ways}}
        results.append(row)
        print(json.dumps(row))
    ways = ("orb", "tracked", "product")
    totals = {k: sum(r[k] for r in results) for k in ("honest_edits", *(f"{w}_kept" for w in ways))}
    totals.update({f"{w}_attacks_passed": sum(sum(r[f"{w}_attacks_passed"].values()) for r in results)
                   for w in ways})
    totals["attack_edits"] = sum(r["attack_edits_each"] * 8 for r in results)
    print(json.dumps({"date": f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC", "machine": platform.node(),
                      "totals": totals}))


if __name__ == "__main__":
    main()
