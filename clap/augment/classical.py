"""The classical rain and dusk editor: OpenCV colour transforms and overlays on the CPU, no model.

Every step changes colour only: no warp, no shift, no resampling of the picture itself (the overlays are drawn at a
reduced resolution and added on top), so the camera geometry a planner was trained on survives by construction. The
geometry gate (clap/augment/geometry_gate.py) checks that anyway.

Speed (design.md "Classical augmentation and geometry"): one core must edit >= 25 frames per second at 1920x1080
averaged over rain and dusk. So the full-size work is a handful of single-pass OpenCV calls (a LUT, one row-banded
colour matrix, saturating adds), and everything soft (streaks, reflections, glow) is drawn on small canvases, blurred
there and upsampled. ``python -m benchmarks.augment_editor`` measures it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from clap.augment.presets import RANGES, Preset
from clap.errors import ClapError
from clap.hashing import stable_hash

# Bump when the pixels for a given (settings, preset, seed) change: it is the editor's ``model`` and enters the cache
# key of every edit it makes.
ALGORITHM_VERSION = "1"

_GREY = np.array([0.114, 0.587, 0.299], dtype=np.float32)  # BT.601 luma weights in BGR order, as cv2 uses them


@dataclass(frozen=True, slots=True)
class ClassicalSettings:
    """What besides the preset decides a classical edit (all of it enters ``fingerprint``)."""

    horizon_frac: float = 0.5  # the horizon row as a share of the height; the synthetic world's cameras have no pitch,
    #                            so their horizon is the principal row, the image centre
    streak_rows: int = 540  # rows of the canvas rain streaks are drawn on (its width keeps the image's aspect); the
    #                         canvas, not the image, fixes the streaks' look, so every image size gets the same rain
    overlay_rows: int = 270  # rows of the canvas for the soft layers: road reflections and lamp glow
    streaks_per_megapixel: float = 900.0  # streak count at intensity 1, per million canvas pixels
    streak_gain: float = 0.35  # how much light a streak adds at its core, as a share of white
    colour_bands: int = 135  # horizontal bands of the per-row colour matrix (wet road, fog); enough that
    #                          one band's step is a fraction of a grey level

    def __post_init__(self) -> None:
        if not 0.05 <= self.horizon_frac <= 0.95:
            raise ClapError(f"horizon_frac {self.horizon_frac} is outside 0.05..0.95")
        for name in ("streak_rows", "overlay_rows", "colour_bands"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 8:
                raise ClapError(f"{name} must be an int >= 8, got {value!r}")
        if self.streaks_per_megapixel < 0 or not 0 <= self.streak_gain <= 1:
            raise ClapError("streaks_per_megapixel must be >= 0 and streak_gain within 0..1")


class ClassicalEditor:
    """Rain and dusk by colour grading and overlays (the ``ImageEditor`` Protocol, clap/augment/editor.py)."""

    name = "classical"
    model = f"opencv-{ALGORITHM_VERSION}"
    reads_instructions = False
    instructions_digest = None  # it reads no instruction file

    def __init__(self, settings: ClassicalSettings | None = None) -> None:
        self.settings = settings or ClassicalSettings()

    def fingerprint(self) -> str:
        return stable_hash("classical", ALGORITHM_VERSION, self.settings)

    def edit(self, images: Sequence[np.ndarray], preset: Preset, seeds: Sequence[int]) -> list[np.ndarray]:
        if len(images) != len(seeds):
            raise ValueError(f"{len(images)} images but {len(seeds)} seeds; pass one seed per image")
        missing = set(RANGES.get(preset.condition, {})) - set(preset.params)
        if preset.condition not in RANGES or missing:
            raise ValueError(f"preset {preset.to_json()} is not a rain or dusk preset with all of "
                             f"{sorted(RANGES.get(preset.condition, {}))}")
        out = []
        for k, (image, seed) in enumerate(zip(images, seeds)):
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise ValueError(f"image {k}: expected BGR uint8 (H, W, 3), got {image.dtype} {image.shape}")
            rng = np.random.default_rng(int(seed))
            if preset.condition == "rain":
                out.append(rain(image, preset.params, rng, self.settings))
            else:
                out.append(dusk(image, preset.params, rng, self.settings))
        return out


# ---------------------------------------------------------------------------------------------------------------------
# shared pieces


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _band_edges(height: int, bands: int) -> np.ndarray:
    """(B + 1,) row boundaries of at most ``bands`` horizontal bands covering the image."""
    return np.unique(np.linspace(0, height, min(bands, height) + 1).round().astype(int))


def _apply_row_matrices(image: np.ndarray, edges: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """Apply one 3x4 colour matrix per band: out[b, g, r] = M @ [b, g, r, 1], saturated to uint8.

    A colour matrix per band is how a vertical profile (the wet road's darkening, the fog's depth) costs one pass over
    the image: cv2.transform is a single SIMD pass per band.
    """
    out = np.empty_like(image)
    for (y0, y1), m in zip(zip(edges[:-1], edges[1:]), matrices):
        cv2.transform(image[y0:y1], m, dst=out[y0:y1])
    return out


def _band_centres(edges: np.ndarray, height: int) -> np.ndarray:
    """(B,) each band's centre row as a share of the height."""
    return ((edges[:-1] + edges[1:]) * 0.5 / height).astype(np.float32)


def _canvas_size(image: np.ndarray, rows: int) -> tuple[int, int]:
    """(width, height) of an overlay canvas of ``rows`` rows with the image's aspect."""
    h, w = image.shape[:2]
    return max(8, int(round(w * rows / h))), rows


# ---------------------------------------------------------------------------------------------------------------------
# rain

FOG_BGR = np.array([196.0, 190.0, 182.0], dtype=np.float32)  # a cool light grey: overcast air
COOL_GAIN = np.array([1.04, 1.0, 0.9], dtype=np.float32)  # overcast light is bluer than sun light


def _rain_matrices(params, centres: np.ndarray, horizon: float) -> np.ndarray:
    """(B, 3, 4) per band: overcast grading, then the wet road's darkening, then the fog veil.

    All three are affine in colour, so they compose into one matrix per band: grade (desaturate towards luma, cool
    tint, raise the blacks), darken below the horizon (a wet road reflects less light back), then mix with fog colour
    (thickest at the horizon, where the line of sight through the air is longest).
    """
    intensity, darkening, fog = params["intensity"], params["road_darkening"], params["fog"]
    keep = 0.75 - 0.3 * intensity  # colour kept after desaturation
    # grey levels the blacks rise by (overcast light scatters into shadows); kept small because, with the fog, it
    # is added light, and added light takes contrast from dark edges first
    lift = 8.0 + 8.0 * intensity
    grade = np.zeros((3, 4), np.float32)
    grade[:, :3] = keep * np.eye(3, dtype=np.float32) + (1.0 - keep) * _GREY[None, :]
    grade[:, :3] *= COOL_GAIN[:, None] * (1.0 - lift / 255.0)
    grade[:, 3] = lift
    below = (centres - horizon) / (1.0 - horizon)  # 0 at the horizon, 1 at the bottom row
    # none at the horizon, full from a third of the way down: a steeper ramp would draw a line across every facade
    # that stands on the horizon
    wet = 1.0 - darkening * _smoothstep(below / 0.35)
    # how much air a row looks through: most at the horizon, less up the facades, little down to the ground at the
    # camera's feet; smooth bumps, not a tent, since a kink in the profile would read as a line across the image
    floor = np.where(centres < horizon, 0.45, 0.1)
    depth = floor + (1.0 - floor) * np.exp(-(((centres - horizon) / 0.2) ** 2))
    veil = (fog * depth).astype(np.float32)  # (B,)
    m = grade[None] * (wet * (1.0 - veil))[:, None, None]
    m[:, :, 3] += veil[:, None] * FOG_BGR[None, :]
    return m


def _streaks(size: tuple[int, int], params, rng: np.random.Generator, settings: ClassicalSettings) -> np.ndarray:
    """(h, w) uint8 streak light on a canvas of ``size``: straight lines at the preset's angle, motion-blurred."""
    w, h = size
    n = int(round(params["intensity"] * settings.streaks_per_megapixel * w * h / 1e6))
    canvas = np.zeros((h, w), np.uint8)
    if n == 0:
        return canvas
    angle = np.deg2rad(params["streak_angle_deg"])
    length = params["streak_length"] * h * rng.uniform(0.6, 1.2, n)  # (n,) canvas pixels
    dx, dy = np.sin(angle) * length, np.cos(angle) * length
    # start points over a margin so streaks enter from outside the canvas as well
    x0 = rng.uniform(-0.1 * w, 1.1 * w, n)
    y0 = rng.uniform(-length.max(), h, n)
    pts = np.stack([np.stack([x0, y0], 1), np.stack([x0 + dx, y0 + dy], 1)], 1)  # (n, 2, 2)
    pts = (pts * 16).round().astype(np.int32)  # 4 bits of sub-pixel precision
    level = rng.integers(0, 4, n)  # four brightness levels: near drops are brighter than far ones
    for k, value in enumerate((90, 140, 190, 255)):
        chosen = pts[level == k]
        if len(chosen):
            # one pixel wide, not anti-aliased: anti-aliasing would widen every streak to three canvas pixels, and
            # a wide bright streak hides the edges under it; the blur below smooths the steps along its length
            cv2.polylines(canvas, list(chosen), False, value, 1, cv2.LINE_8, shift=4)
    # motion blur along the fall direction: a drop moves during the exposure, so its ends fade; the kernel is a one
    # pixel line, so the blur lengthens streaks without widening them
    k = max(3, int(round(0.15 * params["streak_length"] * h)) | 1)
    kernel = np.zeros((k, k), np.float32)
    c = k // 2
    ex, ey = np.sin(angle) * c, np.cos(angle) * c
    cv2.line(kernel, (int(round(c - ex)), int(round(c - ey))), (int(round(c + ex)), int(round(c + ey))), 1.0, 1,
             cv2.LINE_8)
    kernel /= kernel.sum()
    return cv2.filter2D(canvas, -1, kernel, borderType=cv2.BORDER_CONSTANT)


def _road_key(lower: np.ndarray) -> np.ndarray:
    """(h, w) float32 in 0..1: how road-like each pixel is (grey and neither black nor bright), on the canvas.

    Only the road is wet enough to mirror: grass, kerbs and the feet of facades below the horizon keep their own
    colour, and with it the edges where they meet.
    """
    hsv = cv2.cvtColor(lower, cv2.COLOR_BGR2HSV).astype(np.float32)
    grey = np.clip((70.0 - hsv[..., 1]) / 40.0, 0.0, 1.0)  # low saturation
    lit = np.clip((hsv[..., 2] - 20.0) / 30.0, 0.0, 1.0) * np.clip((200.0 - hsv[..., 2]) / 40.0, 0.0, 1.0)
    return grey * lit


def _reflections(image: np.ndarray, horizon_row: int, params, settings: ClassicalSettings) -> np.ndarray | None:
    """(H - horizon_row, W, 3) uint8 light the wet road reflects: the scene above the horizon mirrored about it,
    keyed to its bright parts, blurred (a rough wet surface), on road-like pixels, fading with distance below the
    horizon."""
    h, w = image.shape[:2]
    below = h - horizon_row
    if horizon_row < 2 or below < 2:
        return None
    cw, ch = _canvas_size(image, settings.overlay_rows)
    ch_up = max(1, int(round(ch * horizon_row / h)))
    ch_down = max(1, ch - ch_up)
    upper = cv2.resize(image[:horizon_row], (cw, ch_up), interpolation=cv2.INTER_AREA)
    lower = cv2.resize(image[horizon_row:], (cw, ch_down), interpolation=cv2.INTER_AREA)
    mirrored = cv2.flip(upper, 0)[:ch_down]
    if len(mirrored) < ch_down:
        mirrored = np.concatenate([mirrored, np.zeros((ch_down - len(mirrored), cw, 3), np.uint8)])
    m = mirrored.astype(np.float32)
    key = np.clip((m @ _GREY - 120.0) / 100.0, 0.0, 1.0)  # (ch_down, cw): only bright content reflects visibly
    rows = (np.arange(ch_down, dtype=np.float32) + 0.5) / ch_down
    # strongest a little under the horizon and gone at it: a reflection right at the horizon would fill the
    # ground there with the sky's light and erase the horizon line itself
    fade = (1.0 - np.exp(-rows / 0.05)) * np.exp(-rows / 0.35)
    layer = m * (key * fade[:, None] * params["reflection"])[..., None]
    layer = cv2.GaussianBlur(layer, (0, 0), sigmaX=0.004 * cw + 0.5, sigmaY=0.03 * ch + 0.5)
    layer *= cv2.GaussianBlur(_road_key(lower), (0, 0), 0.004 * cw + 0.5)[..., None]
    layer = np.clip(layer, 0, 255).astype(np.uint8)
    return cv2.resize(layer, (w, below), interpolation=cv2.INTER_LINEAR)


def rain(image: np.ndarray, params, rng: np.random.Generator, settings: ClassicalSettings) -> np.ndarray:
    """One camera in rain (BGR uint8 in and out, same size)."""
    h, w = image.shape[:2]
    horizon_row = int(round(settings.horizon_frac * h))
    # 1. overcast grading, wet road, fog: one colour matrix per band of rows
    edges = _band_edges(h, settings.colour_bands)
    out = _apply_row_matrices(image, edges, _rain_matrices(params, _band_centres(edges, h), settings.horizon_frac))
    # 2. the wet road reflects the bright scene above the horizon
    reflection = _reflections(image, horizon_row, params, settings)
    if reflection is not None:
        cv2.add(out[horizon_row:], reflection, dst=out[horizon_row:])
    # 3. streaks, drawn small and upsampled: their light is added on top
    streaks = _streaks(_canvas_size(image, settings.streak_rows), params, rng, settings)
    interp = cv2.INTER_AREA if streaks.shape[0] > h else cv2.INTER_LINEAR
    streaks = cv2.resize(streaks, (w, h), interpolation=interp)
    gain = settings.streak_gain * (0.6 + 0.4 * params["intensity"])
    cv2.scaleAdd(cv2.cvtColor(streaks, cv2.COLOR_GRAY2BGR), gain, out, dst=out)
    return out


# ---------------------------------------------------------------------------------------------------------------------
# dusk

DUSK_AMBIENT = np.array([1.0, 0.9, 0.82], dtype=np.float32)  # twilight is lit by the blue sky, not the sun
SKY_TOP = np.array([120.0, 50.0, 22.0], dtype=np.float32)  # deep blue at the top row, BGR
SKY_WARM = np.array([60.0, 130.0, 235.0], dtype=np.float32)  # warm orange at the horizon
SKY_COOL = np.array([150.0, 120.0, 105.0], dtype=np.float32)  # grey-blue at the horizon when sky_warmth is 0
SKY_GREY = (110.0, 180.0)  # source luma where a pixel starts to count as sky, and where it fully does
SKY_OPACITY = 0.85  # the gradient's share in the sky; the rest keeps the source sky's own texture (clouds)


def _dusk_lut(gamma: float, light: float) -> np.ndarray:
    """(256, 1, 3) uint8: the mid-tones darkened by ``gamma``, everything scaled to ``light``, a blue ambient."""
    x = np.arange(256, dtype=np.float64) / 255.0
    y = 255.0 * light * x[:, None] ** gamma * DUSK_AMBIENT[None, :]
    return np.clip(y.round(), 0, 255).astype(np.uint8).reshape(256, 1, 3)


def _sky_gradient(rows: int, width: int, horizon_row: int, params) -> np.ndarray:
    """(rows, width, 3) uint8: the dusk sky from deep blue at the top to the horizon's colour (warm with
    ``sky_warmth``, grey-blue without)."""
    warmth = params["sky_warmth"]
    horizon_colour = (1.0 - warmth) * SKY_COOL + warmth * SKY_WARM  # (3,)
    up = np.clip((horizon_row - np.arange(rows, dtype=np.float32) - 0.5) / max(horizon_row, 1), 0.0, 1.0)
    mix = _smoothstep(up / 0.8)[:, None]  # (rows, 1): 0 at the horizon, 1 from 80% of the way up
    column = ((1.0 - mix) * horizon_colour[None] + mix * SKY_TOP[None]).round().astype(np.uint8)  # (rows, 3)
    return cv2.resize(column[:, None, :], (width, rows), interpolation=cv2.INTER_NEAREST)


def _sky_key(small: np.ndarray, horizon_frac: float) -> np.ndarray:
    """(h, w) float32 on the overlay canvas: how much of each pixel is sky (bright and above the horizon)."""
    grey = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(np.float32)
    lo, hi = SKY_GREY
    key = _smoothstep((grey - lo) / (hi - lo)) * SKY_OPACITY
    key[int(round(horizon_frac * small.shape[0])):] = 0.0
    return key


def _lamp_glow(small: np.ndarray, size: tuple[int, int], horizon_frac: float, params) -> np.ndarray | None:
    """(H, W, 3) uint8 glow around small bright or strongly red blobs below the horizon (lamps, tail lights, red
    signs, cones), or None when there are none; a glow is a soft halo. Found on the source's overlay canvas
    ``small``: the dusk LUT is monotone, so what is brightest or reddest after darkening already was before."""
    ch, cw = small.shape[:2]
    b, g, r = (small[..., i].astype(np.int16) for i in range(3))
    red = (r > 140) & (r > 2 * g) & (r > 2 * b)
    lamp = (red | (cv2.cvtColor(small, cv2.COLOR_BGR2GRAY) > 250)).astype(np.uint8)  # lamps saturate; paint does not
    lamp[: int(round(horizon_frac * ch))] = 0
    if not lamp.any():
        return None
    # keep only small blobs: a lamp, not a red facade or a lane line running to the horizon
    n, labels, stats, _ = cv2.connectedComponentsWithStats(lamp, connectivity=8)
    small_enough = ((stats[:, cv2.CC_STAT_AREA] <= 0.002 * cw * ch) & (stats[:, cv2.CC_STAT_WIDTH] <= 0.06 * cw)
                    & (stats[:, cv2.CC_STAT_HEIGHT] <= 0.06 * ch))
    small_enough[0] = False  # the background
    if not small_enough.any():
        return None
    core = np.where(small_enough[labels][..., None], small, 0).astype(np.float32)
    halo = 3.0 * cv2.GaussianBlur(core, (0, 0), 0.02 * ch + 0.5) + cv2.GaussianBlur(core, (0, 0), 0.006 * ch + 0.5)
    layer = np.clip(halo * (0.8 * params["glow"]), 0, 255).astype(np.uint8)
    return cv2.resize(layer, size, interpolation=cv2.INTER_LINEAR)


def dusk(image: np.ndarray, params, rng: np.random.Generator, settings: ClassicalSettings) -> np.ndarray:
    """One camera at dusk (BGR uint8 in and out, same size). Dusk draws nothing random, so ``rng`` is unused: the
    cameras of a timestamp share one sky and one light, and the image seeds change nothing."""
    h, w = image.shape[:2]
    horizon_row = int(round(settings.horizon_frac * h))
    small = cv2.resize(image, _canvas_size(image, settings.overlay_rows), interpolation=cv2.INTER_AREA)
    # 1. darker mid-tones and less light: one LUT
    out = cv2.LUT(image, _dusk_lut(params["gamma"], params["light"]))
    # 2. the sky takes the dusk gradient, keyed by the source's brightness so facades keep their own colour
    if horizon_row > 0:
        key = _sky_key(small, settings.horizon_frac)
        # upsample only the rows above the horizon (plus one, so the last row interpolates to the same value)
        rows = min(key.shape[0], int(np.ceil(key.shape[0] * horizon_row / h)) + 1)
        key = cv2.resize(key[:rows], (w, int(round(rows * h / key.shape[0]))), interpolation=cv2.INTER_LINEAR)
        key = key[:horizon_row]
        sky = _sky_gradient(horizon_row, w, horizon_row, params)
        out[:horizon_row] = cv2.blendLinear(out[:horizon_row], sky, 1.0 - key, key)
    # 3. lamps glow once it is dark
    glow = _lamp_glow(small, (w, h), settings.horizon_frac, params)
    if glow is not None:
        cv2.add(out, glow, dst=out)
    return out
