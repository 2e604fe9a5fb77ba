"""The world's own weather and light: how rain and dusk change what the renderer draws.

A ``Look`` changes colours the renderer computes from the scene itself, which an image editor cannot reproduce
exactly: each quad's fog comes from its own depth, a wet road reflects the sky more at grazing angles (Schlick's
Fresnel term on the camera's angle to the ground), vehicles' lamps are panels of their own front and rear faces
(so they sit exactly where the box is), and their glow reflects on the wet road below them. What is drawn over the
finished image (rain streaks, water drops on the lens, sensor noise) comes from a generator the caller seeds per
frame and camera. Geometry never changes: a look only recolours quads and draws over the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from clap.conditions import CONDITIONS  # noqa: F401  (the world's weather besides the clear day it is recorded in)
BGR = tuple[int, int, int]


@dataclass(frozen=True, slots=True)
class Look:
    name: str
    sky_top: BGR  # the sky's colour at the top of the image and at the horizon (a vertical gradient)
    sky_horizon: BGR
    light: float  # daylight on every lit surface (1: the clear day)
    ground_light: float  # extra dimming of road, paint and grass (wet asphalt is darker; at dusk the ground is)
    wet: float  # 0..1: how much of the Fresnel reflection of the sky a road surface shows
    visibility: float  # m: fog keeps exp(-depth / visibility) of a surface's colour (inf: no fog)
    fog: BGR
    veil: float  # 0..1 scattered light over the whole image (lower contrast)
    lamps: float  # brightness of vehicles' lamps (0: off)
    glare: float  # strength of the bloom around lamps
    streaks: float  # rain streaks per 1000 pixels
    drops: int  # water drops on the lens (most; each frame draws 0..drops)
    noise: float  # sensor noise (std of 8-bit levels at full exposure gain)


LOOKS = {
    "rain": Look("rain", sky_top=(110, 108, 105), sky_horizon=(140, 138, 135), light=0.5, ground_light=0.6, wet=0.85,
                 visibility=22.0, fog=(128, 126, 123), veil=0.18, lamps=0.75, glare=1.0, streaks=16.0, drops=10,
                 noise=3.0),
    "dusk": Look("dusk", sky_top=(60, 28, 20), sky_horizon=(50, 95, 190), light=0.2, ground_light=0.6, wet=0.0,
                 visibility=150.0, fog=(45, 38, 42), veil=0.03, lamps=1.0, glare=1.3, streaks=0.0, drops=0,
                 noise=8.0),
}

HEADLAMP, TAIL_LAMP = (200, 235, 255), (40, 30, 255)  # BGR: warm white forward, red behind
_LAMP_BAND = (0.45, 0.68)  # lamps sit in this band of a vehicle's height ...
_LAMP_SIDES = (0.28, 0.72)  # ... and outside this middle part of its width
_WATER_R0 = 0.02  # reflectance of water seen head-on (Schlick's R0 for n = 1.33)
_STREAK_LEVELS = (0.4, 0.52, 0.64, 0.76)  # opacities of rain streaks: nearer drops are brighter


def look(condition: str) -> Look:
    try:
        return LOOKS[condition]
    except KeyError:
        raise ValueError(f"unknown weather condition {condition!r}; expected one of {sorted(LOOKS)}") from None


def lamp_faces(box_quads: np.ndarray, colour: BGR) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A vehicle's five faces (clap.sim.render.box_quads: front, right, rear, left, top) with the front and rear
    faces tiled so that two panels on each are lamps: (F, 4, 3) quads, (F, 3) colours, (F,) lamp colour index
    (0 none, 1 headlamp, 2 tail lamp). The tiles cover each face exactly, so nothing moves and no tile overlaps."""
    quads, colours, kinds = [], [], []
    us = (0.0, _LAMP_SIDES[0], _LAMP_SIDES[1], 1.0)
    vs = (0.0, _LAMP_BAND[0], _LAMP_BAND[1], 1.0)
    for k, face in enumerate(box_quads):
        if k not in (0, 2):
            quads.append(face), colours.append(colour), kinds.append(0)
            continue
        a, across, up = face[0], face[1] - face[0], face[3] - face[0]  # corner 0, its bottom edge, its upright edge
        for j in range(3):
            for i in range(3):
                corners = [(us[i], vs[j]), (us[i + 1], vs[j]), (us[i + 1], vs[j + 1]), (us[i], vs[j + 1])]
                quads.append(np.array([a + u * across + v * up for u, v in corners]))  # the face's own winding
                lamp = j == 1 and i != 1
                colours.append(colour), kinds.append((1 if k == 0 else 2) if lamp else 0)
    return np.stack(quads), np.array(colours, np.float64), np.array(kinds, np.int8)


def lamp_colours(kinds: np.ndarray, look_: Look) -> np.ndarray:
    """(N, 3) emitted colour of each lamp kind under ``look_`` (0 for non-lamps)."""
    table = np.array([(0, 0, 0), HEADLAMP, TAIL_LAMP], np.float64) * look_.lamps
    return table[kinds]


def fog_keep(depth: np.ndarray, look_: Look) -> np.ndarray:
    """Fraction of a surface's own colour that reaches the camera through fog at ``depth`` metres."""
    return np.exp(-np.maximum(depth, 0.0) / look_.visibility)


def surface_colours(colours: np.ndarray, depth: np.ndarray, look_: Look, ground: bool, cam_height: float,
                    paved: bool = True) -> np.ndarray:
    """(P, 3) colours of lit surfaces at ``depth`` (camera z, m) under ``look_``: ground is dimmer, and a paved ground
    (road, paint) is wet, a mirror at grazing angles; grass is not."""
    out = colours * look_.light
    if ground:
        out = out * look_.ground_light
        if look_.wet > 0 and paved:
            # the camera sees the road at angle atan(h / depth) to the plane: cos(incidence) = sin(that angle)
            cos_i = cam_height / np.hypot(cam_height, np.maximum(depth, 1e-3))
            fresnel = _WATER_R0 + (1 - _WATER_R0) * (1 - cos_i) ** 5
            r = (look_.wet * fresnel)[:, None]
            out = out * (1 - r) + np.asarray(look_.sky_horizon, np.float64) * r
    keep = fog_keep(depth, look_)[:, None]
    return out * keep + np.asarray(look_.fog, np.float64) * (1 - keep)


def lamp_through_fog(colours: np.ndarray, depth: np.ndarray, look_: Look) -> np.ndarray:
    """Lamps are bright: their light carries twice as far through the fog as a lit surface's does."""
    keep = np.sqrt(fog_keep(depth, look_))[:, None]
    return colours * keep + np.asarray(look_.fog, np.float64) * (1 - keep)


def background(height: int, width: int, horizon: int, fy: float, cy: float, cam_height: float,
               grass: BGR, look_: Look) -> np.ndarray:
    """(H, W, 3) float sky gradient above the horizon and grass below it, each ground row fogged at its own depth."""
    img = np.empty((height, width, 3), np.float64)
    if horizon > 0:
        u = (np.arange(horizon) / max(1, horizon - 1))[:, None] ** 1.5
        img[:horizon] = (np.asarray(look_.sky_top) * (1 - u) + np.asarray(look_.sky_horizon) * u)[:, None]
    rows = np.arange(horizon, height)
    if len(rows):
        depth = fy * cam_height / np.maximum(rows + 0.5 - cy, 1e-3)  # the flat ground seen at each image row
        img[horizon:] = surface_colours(np.tile(np.asarray(grass, np.float64), (len(rows), 1)), depth, look_,
                                        ground=True, cam_height=cam_height, paved=False)[:, None]
    return img


def finish(img: np.ndarray, glow: np.ndarray | None, horizon: int, look_: Look, rng: np.random.Generator) -> np.ndarray:
    """Everything between the scene and the sensor, drawn over the rendered (H, W, 3) uint8 image.

    glow: (H, W, 3) the lamps' light where they are visible (None: no lamps). The order follows the light's path:
    lamp bloom and its reflection on the wet road, scattered veil, rain streaks and lens drops, then sensor noise.
    """
    h, w = img.shape[:2]
    scale = w / 128.0  # effects are sized for the 128-pixel default and scale with the image
    out = img.astype(np.float32)
    if glow is not None and look_.glare > 0 and glow.any():
        sigma = max(1.0, 2.5 * scale)
        out += look_.glare * cv2.GaussianBlur(glow, (0, 0), sigma)
        if look_.wet > 0 and horizon < h:
            # a wet road mirrors each lamp as a vertical streak below it
            length = max(3, int(round(h * 0.35)))
            kernel = np.zeros((2 * length + 1, 1), np.float32)
            kernel[:length + 1, 0] = np.linspace(1.0, 0.2, length + 1) / length * 4.0
            smear = cv2.filter2D(glow, -1, kernel[::-1], anchor=(0, length), borderType=cv2.BORDER_CONSTANT)
            smear[:horizon] = 0
            out += look_.wet * cv2.GaussianBlur(smear, (0, 0), max(0.8, scale))
    if look_.veil > 0:
        out = out * (1 - look_.veil) + np.asarray(look_.fog, np.float32) * look_.veil
    if look_.streaks > 0:
        out = _rain_streaks(out, rng, look_.streaks, scale)
    if look_.drops > 0:
        out = _lens_drops(out, rng, int(rng.integers(0, look_.drops + 1)), scale)
    if look_.noise > 0:
        out += look_.noise * rng.standard_normal(out.shape, dtype=np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _rain_streaks(img: np.ndarray, rng: np.random.Generator, per_1000: float, scale: float) -> np.ndarray:
    """Falling drops lit by the overcast sky: short, bright, slanted, half-transparent lines in front of everything."""
    h, w = img.shape[:2]
    n = int(rng.poisson(per_1000 * h * w / 1000.0))
    if n == 0:
        return img
    slant = rng.normal(0.25, 0.08)  # the wind's angle from vertical, shared by the frame's drops
    x0, y0 = rng.uniform(-0.1 * w, 1.1 * w, n), rng.uniform(-0.2 * h, h, n)
    length = rng.uniform(0.06, 0.2, n) * h
    angle = slant + rng.normal(0, 0.04, n)
    x1, y1 = x0 + length * np.sin(angle), y0 + length * np.cos(angle)
    ends = (np.stack([np.column_stack([x0, y0]), np.column_stack([x1, y1])], axis=1) * 16).astype(np.int32)
    strength = rng.integers(0, len(_STREAK_LEVELS), n)
    mask = np.zeros((h, w), np.float32)
    thickness = max(1, int(round(scale)))
    for level, value in enumerate(_STREAK_LEVELS):  # one call per opacity, fainter first
        lines = list(ends[strength == level])
        if lines:
            cv2.polylines(mask, lines, False, value, thickness, cv2.LINE_AA, shift=4)
    alpha = np.clip(mask, 0, 0.85)[..., None]
    return img * (1 - alpha) + np.float32(215.0) * alpha


def _lens_drops(img: np.ndarray, rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """Water on the lens: discs through which the scene is blurred out of focus and a little brighter."""
    if n == 0:
        return img
    h, w = img.shape[:2]
    blurred = cv2.GaussianBlur(img, (0, 0), max(1.5, 3.0 * scale)) * np.float32(1.08) + np.float32(6.0)
    mask = np.zeros((h, w), np.float32)
    for _ in range(n):
        r = rng.uniform(0.04, 0.12) * w
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        ry = r * rng.uniform(0.7, 1.0)
        cv2.ellipse(mask, (int(cx * 16), int(cy * 16)), (int(r * 16), int(ry * 16)), 0, 0, 360, 1.0, -1,
                    cv2.LINE_AA, shift=4)
    alpha = cv2.GaussianBlur(mask, (0, 0), max(0.7, scale))[..., None]
    return img * (1 - alpha) + blurred * alpha
