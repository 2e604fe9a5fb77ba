"""The geometry gate: an edit may change how a scene looks, never where anything is.

Two checks on each (source, edit) pair of one camera (design.md "Classical augmentation and geometry"):

1. Global motion. ORB features of both images, brute-force Hamming matching, and a RANSAC similarity fit
   (``cv2.estimateAffinePartial2D``: shift, rotation, uniform scale). If the fitted motion moves an image corner by
   more than the allowed shift, the edit has zoomed, rotated or shifted the view. Too few matches to fit it is a
   failure too: nothing then shows that the geometry survived.
2. Local content. Per tile of a grid, the share of the source's edges that the edit still has within a small radius
   (source -> edit recall). A pasted object or an erased region removes the source's edges in its tile. Edges the edit
   adds (rain streaks, glare) cannot raise recall: thin bright lines are opened away in both images first, and only
   source edges are counted.

Both start from one working image per input, so a 128x72 world render and a 1920x1080 camera are judged alike; every
score is reported in source pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from clap.errors import ClapError


@dataclass(frozen=True, slots=True)
class GateSettings:
    """The gate's thresholds and working sizes (they enter the cache key of every gated edit)."""

    max_corner_shift_px: float = 4.0  # source pixels a corner may move under the fitted similarity ...
    max_corner_shift_frac: float = 0.01  # ... and at most this share of the image diagonal: on a 128x72 render 4 px
    #                                      is 3% of the width, more than a 3% zoom moves a corner (2.2 px)
    min_tile_edge_recall: float = 0.5  # the worst tile's share of source edges the edit keeps
    tiles: tuple[int, int] = (4, 4)  # (columns, rows) of the recall grid
    min_tile_edges: float = 0.5  # a tile counts when its source edges are at least this many tile widths long
    work_long_side: int = 768  # the longer side, pixels, of the working image both checks start from
    streak_width_px: int = 5  # bright lines thinner than this (working pixels) are opened away first
    log_offset: float = 4.0  # grey levels: the working image is log(1 + grey / offset), where a dusk's gamma and
    #                           light level scale and shift contrast instead of crushing it; the offset bounds how
    #                           far the darkest levels (and their noise) are stretched
    shading_sigma_px: float = 4.0  # working pixels: shading smoother than this is removed before ORB
    detail_gain: float = 2.0  # and the detail left is amplified this much around mid-grey
    orb_features: int = 1500
    orb_fast_threshold: int = 5  # FAST corner contrast on the detail image
    search_frac: float = 0.05  # a match is searched within this share of the working diagonal (guided matching)
    ratio: float = 0.9  # Lowe's ratio test on the two nearest Hamming neighbours within that window
    ransac_px: float = 1.0  # RANSAC inlier threshold, working pixels: an honest edit moves nothing, so its matches
    #                         sit within a pixel, and a looser threshold lets a biased fit win ...
    ransac_source_px: float = 0.5  # ... but never tighter than this share of a source pixel: on an upscaled render a
    #                                working pixel is a fraction of a source pixel, finer than features are located
    min_matches: int = 12  # RANSAC inliers needed; fewer and the gate cannot see the geometry
    canny: tuple[float, float] = (20.0, 50.0)  # the source's hysteresis thresholds on the log-grey image
    edit_contrast: float = 0.3  # the edit's thresholds are these times the source's: a fog veil may take more than
    #                             half of a dark edge's contrast and keep the edge, erased or covered content has none
    edge_radius_px: int = 2  # working pixels an edit edge may sit from the source edge it stands for

    def __post_init__(self) -> None:
        if self.max_corner_shift_px <= 0 or self.max_corner_shift_frac <= 0:
            raise ClapError("max_corner_shift_px and max_corner_shift_frac must be positive")
        if not 0.0 <= self.min_tile_edge_recall <= 1.0:
            raise ClapError(f"min_tile_edge_recall {self.min_tile_edge_recall} is outside 0..1")
        if len(self.tiles) != 2 or min(self.tiles) < 1:
            raise ClapError(f"tiles must be (columns, rows) >= 1, got {self.tiles!r}")
        if self.min_matches < 3 or self.work_long_side < 64 or self.streak_width_px < 1:
            raise ClapError("min_matches must be >= 3, work_long_side >= 64 and streak_width_px >= 1")
        if not 0.0 < self.edit_contrast <= 1.0:
            raise ClapError(f"edit_contrast {self.edit_contrast} is outside (0, 1]")

    def corner_limit(self, width: int, height: int) -> float:
        """The largest corner shift allowed on a ``width`` x ``height`` image, source pixels."""
        return min(self.max_corner_shift_px, self.max_corner_shift_frac * float(np.hypot(width, height)))


@dataclass(frozen=True, slots=True)
class GateScores:
    corner_shift_px: float  # largest corner displacement of the fitted similarity, source pixels (inf: no fit)
    min_tile_edge_recall: float  # the worst counted tile's recall (1.0 when no tile holds enough source edges)
    n_matches: int  # matches after the ratio test, one per edit feature
    n_inliers: int  # of those, RANSAC inliers of the similarity
    passed: bool
    reason: str  # empty when passed; else why not


def _log_lut(offset: float) -> np.ndarray:
    """(256,) uint8: grey level x -> log(1 + x / offset), scaled to 0..255."""
    x = np.arange(256, dtype=np.float64)
    return np.round(255.0 * np.log1p(x / offset) / np.log1p(255.0 / offset)).astype(np.uint8)


def working_image(bgr: np.ndarray, settings: GateSettings) -> tuple[np.ndarray, float]:
    """(log-grey working image, working pixels per source pixel): what both checks start from.

    Resized so its longer side is ``work_long_side`` (tiny renders are upscaled so their corners get ORB's 31-pixel
    patches; large cameras are downscaled for speed); thin bright lines (rain streaks, a diffusion model's drizzle)
    are opened away, so they make neither features nor edges; then grey levels go to a log scale.
    """
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"expected a BGR uint8 image (H, W, 3), got {bgr.dtype} {bgr.shape}")
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    scale = settings.work_long_side / max(h, w)
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA if scale < 1.0 else cv2.INTER_CUBIC)
    k = settings.streak_width_px
    grey = cv2.morphologyEx(grey, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return cv2.LUT(grey, _log_lut(settings.log_offset)), scale


def feature_image(work: np.ndarray, settings: GateSettings) -> np.ndarray:
    """The working image, stretched to full range, less its smooth shading: what ORB sees.

    ORB's binary tests compare pixel pairs across a 31-pixel patch; on the flat faces of a render most pairs differ by
    a grey level or two, so any smooth change of light over the patch (a fog veil thickening towards the horizon, a
    sky gradient, a wet road's darkening) flips them and the descriptors stop matching. Subtracting a blur keeps
    corners and fine texture (sensor and JPEG noise included, which a colour edit keeps in place) and removes the
    shading, so an edit that only re-lights the scene keeps its features. Measured on world renders at 1920x1080:
    honest rain edits with under 12 inliers fell from about half to 4%.
    """
    f = cv2.normalize(work, None, 0, 255, cv2.NORM_MINMAX).astype(np.float32)
    detail = f - cv2.GaussianBlur(f, (0, 0), settings.shading_sigma_px)
    return cv2.convertScaleAbs(detail, alpha=settings.detail_gain, beta=128.0)


def fit_similarity(src: np.ndarray, dst: np.ndarray, scale: float, settings: GateSettings
                   ) -> tuple[np.ndarray | None, int, int]:
    """(2x3 similarity from working source to working edit pixels or None, matches, RANSAC inliers) of two feature
    images; ``scale`` is working pixels per source pixel (the RANSAC threshold is partly in source pixels)."""
    orb = cv2.ORB_create(nfeatures=settings.orb_features, fastThreshold=settings.orb_fast_threshold)
    kp_s, des_s = orb.detectAndCompute(src, None)
    kp_d, des_d = orb.detectAndCompute(dst, None)
    if des_s is None or des_d is None or len(kp_s) < 2 or len(kp_d) < 2:
        return None, 0, 0
    # Guided matching: an edit the gate could keep moves nothing by more than a few pixels, so a source feature is
    # only compared with edit features within ``search_frac`` of the diagonal. Flat renders repeat the same corner
    # (lane dashes, box edges) across the image, and without the window the ratio test discards all of them. Motion
    # beyond the window leaves too few matches, which fails as it should.
    ps = np.float32([k.pt for k in kp_s])  # (S, 2)
    pd = np.float32([k.pt for k in kp_d])  # (D, 2)
    radius = settings.search_frac * float(np.hypot(*src.shape))
    d2 = (ps * ps).sum(1)[:, None] + (pd * pd).sum(1)[None, :] - 2.0 * ps @ pd.T  # (S, D) squared distances
    window = (d2 <= radius * radius).astype(np.uint8)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(des_s, des_d, k=2, mask=window)
    good = [p[0] for p in pairs if len(p) == 1 or (len(p) == 2 and p[0].distance < settings.ratio * p[1].distance)]
    # one source feature per edit feature (the closest): otherwise a cluster of edit corners (a glint) collects many
    # source matches, and a similarity of scale zero that maps them all onto it wins the RANSAC vote
    best: dict[int, cv2.DMatch] = {}
    for m in good:
        if m.trainIdx not in best or m.distance < best[m.trainIdx].distance:
            best[m.trainIdx] = m
    good = sorted(best.values(), key=lambda m: m.queryIdx)
    if len(good) < settings.min_matches:
        return None, len(good), 0
    a = np.float32([kp_s[m.queryIdx].pt for m in good])
    b = np.float32([kp_d[m.trainIdx].pt for m in good])
    threshold = max(settings.ransac_px, settings.ransac_source_px * scale)
    matrix, inliers = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                                  maxIters=2000, confidence=0.995, refineIters=10)
    if matrix is None or inliers is None:
        return None, len(good), 0
    return matrix, len(good), int(inliers.sum())


def corner_shift(matrix: np.ndarray, width: int, height: int, scale: float) -> float:
    """Largest displacement of the source's four corners under ``matrix`` (working pixels), in source pixels."""
    corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], np.float64) * scale
    moved = corners @ matrix[:, :2].T + matrix[:, 2]
    return float(np.linalg.norm(moved - corners, axis=1).max() / scale)


def edge_image(bgr: np.ndarray, settings: GateSettings) -> np.ndarray:
    """(h, w, 3) uint8: the colour image the recall check finds edges in, log-scaled per channel.

    In colour, not grey: a blue facade on green grass can have the grass's luma, and a grey edge that faint comes and
    goes with any re-grading. At the source's own size when it is smaller than the working size (upscaling adds no
    edges, and the radius an edit edge may sit off is then in source pixels), else at the working size; thin bright
    lines are opened away as in ``working_image`` (at a small size there are none: they blur into the picture).
    """
    h, w = bgr.shape[:2]
    scale = min(1.0, settings.work_long_side / max(h, w))
    if scale < 1.0:
        bgr = cv2.resize(bgr, (max(1, int(round(w * scale))), max(1, int(round(h * scale)))),
                         interpolation=cv2.INTER_AREA)
    k = int(round(settings.streak_width_px * max(bgr.shape[:2]) / settings.work_long_side))
    if k >= 3:
        bgr = cv2.morphologyEx(bgr, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return cv2.LUT(bgr, _log_lut(settings.log_offset))


def edge_map(image: np.ndarray, settings: GateSettings, contrast: float = 1.0) -> np.ndarray:
    """(h, w) bool Canny edges of an ``edge_image``, lightly blurred; the strongest channel's gradient counts.
    ``contrast`` scales the thresholds."""
    lo, hi = settings.canny
    return cv2.Canny(cv2.GaussianBlur(image, (0, 0), 1.0), lo * contrast, hi * contrast, L2gradient=True) > 0


def _tiles(shape: tuple[int, int], settings: GateSettings) -> list[tuple[slice, slice]]:
    """(rows, columns) slices of the recall grid's tiles, row-major."""
    h, w = shape
    cols, rows = settings.tiles
    ys = np.linspace(0, h, rows + 1).round().astype(int)
    xs = np.linspace(0, w, cols + 1).round().astype(int)
    return [(slice(y0, y1), slice(x0, x1)) for y0, y1 in zip(ys[:-1], ys[1:]) for x0, x1 in zip(xs[:-1], xs[1:])]


def source_tile_edges(source_bgr: np.ndarray, settings: GateSettings | None = None) -> np.ndarray:
    """(rows, columns) int: the source edge pixels the recall check counts in each tile."""
    settings = settings or GateSettings()
    edges = edge_map(edge_image(source_bgr, settings), settings)
    counts = [int(edges[tile].sum()) for tile in _tiles(edges.shape, settings)]
    return np.array(counts).reshape(settings.tiles[1], settings.tiles[0])


def tile_recalls(source_edges: np.ndarray, edited_edges: np.ndarray, settings: GateSettings) -> list[float]:
    """Recall of each tile that holds enough source edges, row-major."""
    # the radius is set at the working size; a smaller edge image (a tiny render's own size) gets it scaled down,
    # never below one pixel, so the tolerance stays the same share of the picture
    r = max(1, int(round(settings.edge_radius_px * max(source_edges.shape) / settings.work_long_side)))
    near = cv2.dilate(edited_edges.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    found = source_edges & (near > 0)
    recalls = []
    for rows, cols in _tiles(source_edges.shape, settings):
        total = int(source_edges[rows, cols].sum())
        if total >= max(3.0, settings.min_tile_edges * (cols.stop - cols.start)):
            recalls.append(int(found[rows, cols].sum()) / total)
    return recalls


def check_geometry(source_bgr: np.ndarray, edited_bgr: np.ndarray, settings: GateSettings | None = None) -> GateScores:
    """Whether ``edited_bgr`` keeps the geometry of ``source_bgr`` (both BGR uint8 (H, W, 3), the same size)."""
    settings = settings or GateSettings()
    if source_bgr.shape != edited_bgr.shape:
        raise ValueError(f"the edit is {edited_bgr.shape[1::-1]} but the source is {source_bgr.shape[1::-1]}; an "
                         "editor must return images of the source's size")
    h, w = source_bgr.shape[:2]
    src, scale = working_image(source_bgr, settings)
    dst, _ = working_image(edited_bgr, settings)
    matrix, n_matches, n_inliers = fit_similarity(feature_image(src, settings), feature_image(dst, settings), scale,
                                                  settings)
    shift = corner_shift(matrix, w, h, scale) if matrix is not None else float("inf")
    recalls = tile_recalls(edge_map(edge_image(source_bgr, settings), settings),
                           edge_map(edge_image(edited_bgr, settings), settings, settings.edit_contrast), settings)
    recall = min(recalls) if recalls else 1.0
    limit = settings.corner_limit(w, h)
    reasons = []
    if matrix is None or n_inliers < settings.min_matches:
        reasons.append(f"too few feature matches to fit the geometry ({n_inliers} inliers of {n_matches} matches; "
                       f"need {settings.min_matches})")
    elif shift > limit:
        reasons.append(f"a corner moved {shift:.1f} px (limit {limit:.1f} px): the view was shifted, zoomed, rotated "
                       "or warped")
    if recall < settings.min_tile_edge_recall:
        reasons.append(f"a tile kept {recall:.0%} of its source edges (need {settings.min_tile_edge_recall:.0%}): "
                       "content was added, removed or moved")
    return GateScores(shift, recall, n_matches, n_inliers, not reasons, "; ".join(reasons))
