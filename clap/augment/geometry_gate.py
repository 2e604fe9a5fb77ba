"""The geometry gate: an edit may change how a scene looks, never where anything is.

Two checks on each (source, edit) pair of one camera (design.md "Classical augmentation and geometry"):

1. Global motion: point correspondences between source and edit, and a RANSAC similarity fit of them
   (``cv2.estimateAffinePartial2D``: shift, rotation, uniform scale). If the fitted motion moves an image corner by
   more than the allowed shift, the edit has zoomed, rotated or shifted the view. Too few correspondences to fit it
   is a failure too: nothing then shows that the geometry survived. The correspondences come two ways by size:
   - an image shorter than ``track_below_px`` (a world render): the source's Shi-Tomasi corners, tracked into the
     edit by pyramidal Lucas-Kanade on contrast-normalised images and back again, a track that does not return
     where it started being dropped;
   - a camera: ORB features of both images, Hamming matching within a window around each source feature.
   On renders tracking kept more honest edits and let no attack through where ORB let zooms and turns of a 64x36
   render pass, at a fifth of ORB's time (ORB needs the render upscaled to 768 px for its 31-pixel patches); on
   1920x1080 cameras ORB rejected more shifts and zooms, whose tracks slide along the long straight edges of a
   plain view (docs/augmentation.md, "The geometry gate").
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
class GeometryGateSettings:
    """The gate's thresholds and working sizes (they enter the cache key of every gated edit)."""

    max_corner_shift_px: float = 4.0  # source pixels a corner may move under the fitted similarity ...
    max_corner_shift_frac: float = 0.01  # ... and at most this share of the image diagonal: on a 128x72 render 4 px
    #                                      is 3% of the width, more than a 3% zoom moves a corner (2.2 px)
    min_tile_edge_recall: float = 0.5  # the worst tile's share of source edges the edit keeps
    tiles: tuple[int, int] = (4, 4)  # (columns, rows) of the recall grid
    min_tile_edges: float = 1.0  # a tile counts when its source edges are at least one tile width long: a shorter
    #                              run (a sliver of kerb) makes the worst tile's recall a coin toss
    work_long_side: int = 768  # an image this long (pixels) or longer is halved while it stays this long ...
    upscale: int = 2  # ... and a shorter one is upscaled this many times: see ``prepare``
    track_below_px: int = 768  # the motion check tracks corners on an image shorter than this, else matches ORB
    streak_width_px: int = 5  # bright lines thinner than this (working pixels) are opened away first
    log_offset: float = 4.0  # grey levels: the working image is log(1 + grey / offset), where a dusk's gamma and
    #                           light level scale and shift contrast instead of crushing it; the offset bounds how
    #                           far the darkest levels (and their noise) are stretched
    # tracking (images shorter than track_below_px)
    contrast_sigma_px: float = 2.0  # working pixels (at least source pixels): the neighbourhood over which local
    #                                 mean and contrast are normalised away before tracking (``tracking_image``)
    max_corners: int = 300  # Shi-Tomasi corners of the source tracked into the edit
    corner_quality: float = 0.003  # a corner's response is at least this share of the image's best: a plain view's
    #                                one strong corner (a box against the sky) otherwise leaves too few to track
    corner_spacing_px: float = 3.0  # source pixels between two corners, at least three working pixels
    track_window_px: int = 21  # Lucas-Kanade window, working pixels (odd)
    min_eigen: float = 1e-3  # Lucas-Kanade's floor on a window's smaller gradient eigenvalue (per pixel)
    pyramid_levels: int = 3  # above the working image: motions of several windows are still measured, not lost
    roundtrip_px: float = 0.5  # a track must come back within this many working pixels of where it started ...
    roundtrip_source_px: float = 0.5  # ... or this share of a source pixel, whichever is larger
    # ORB (cameras)
    shading_sigma_px: float = 4.0  # working pixels: shading smoother than this is removed before ORB
    detail_gain: float = 2.0  # and the detail left is amplified this much around mid-grey
    orb_features: int = 1000
    orb_fast_threshold: int = 5  # FAST corner contrast on the detail image
    search_frac: float = 0.05  # a match is searched within this share of the working diagonal, across and down
    ratio: float = 0.9  # Lowe's ratio test on the two nearest Hamming neighbours within that window
    # both
    ransac_px: float = 1.0  # RANSAC inlier threshold, working pixels: an honest edit moves nothing, so its matches
    #                         sit within a pixel, and a looser threshold lets a biased fit win ...
    ransac_source_px: float = 0.5  # ... but never tighter than this share of a source pixel: on an upscaled render a
    #                                working pixel is a fraction of a source pixel, finer than corners are located
    min_matches: int = 12  # RANSAC inliers needed; fewer and the gate cannot see the geometry
    canny: tuple[float, float] = (20.0, 50.0)  # the source's hysteresis thresholds on the log-grey image
    edit_contrast: float = 0.3  # the edit's thresholds are these times the source's: a fog veil may take more than
    #                             half of a dark edge's contrast and keep the edge, erased or covered content has none
    edge_radius_px: int = 2  # edge-image pixels an edit edge may sit from the source edge it stands for
    orientation_bins: int = 8  # ... and it must run the same way: gradient orientation in this many bins over 180
    #                            degrees, the same or a neighbouring bin

    def __post_init__(self) -> None:
        if self.max_corner_shift_px <= 0 or self.max_corner_shift_frac <= 0:
            raise ClapError("max_corner_shift_px and max_corner_shift_frac must be positive")
        if not 0.0 <= self.min_tile_edge_recall <= 1.0:
            raise ClapError(f"min_tile_edge_recall {self.min_tile_edge_recall} is outside 0..1")
        if len(self.tiles) != 2 or min(self.tiles) < 1:
            raise ClapError(f"tiles must be (columns, rows) >= 1, got {self.tiles!r}")
        if self.min_matches < 3 or self.work_long_side < 64 or self.streak_width_px < 1 or self.upscale < 1:
            raise ClapError("min_matches must be >= 3, work_long_side >= 64, streak_width_px >= 1 and upscale >= 1")
        if self.track_window_px < 5 or self.track_window_px % 2 == 0 or self.pyramid_levels < 0:
            raise ClapError(f"track_window_px must be odd and >= 5 (got {self.track_window_px}) and pyramid_levels "
                            f">= 0 (got {self.pyramid_levels})")
        if not 0.0 < self.edit_contrast <= 1.0:
            raise ClapError(f"edit_contrast {self.edit_contrast} is outside (0, 1]")

    def corner_limit(self, width: int, height: int) -> float:
        """The largest corner shift allowed on a ``width`` x ``height`` image, source pixels."""
        return min(self.max_corner_shift_px, self.max_corner_shift_frac * float(np.hypot(width, height)))


@dataclass(frozen=True, slots=True)
class GateScores:
    corner_shift_px: float  # largest corner displacement of the fitted similarity, source pixels (inf: no fit)
    min_tile_edge_recall: float  # the worst counted tile's recall (1.0 when no tile holds enough source edges)
    n_matches: int  # correspondences: a render's corners tracked there and back, a camera's ORB matches
    n_inliers: int  # of those, RANSAC inliers of the similarity
    passed: bool
    reason: str  # empty when passed; else why not


def _log_lut(offset: float) -> np.ndarray:
    """(256,) uint8: grey level x -> log(1 + x / offset), scaled to 0..255."""
    x = np.arange(256, dtype=np.float64)
    return np.round(255.0 * np.log1p(x / offset) / np.log1p(255.0 / offset)).astype(np.uint8)


@dataclass(frozen=True, slots=True)
class Prepared:
    """One image as both checks see it."""

    work: np.ndarray  # (h, w) uint8 log-grey at the working size: what the motion check's image is made from
    edges: np.ndarray  # (h', w', 3) uint8 log-BGR at the edge size: what the recall check finds edges in
    scale: float  # working pixels per source pixel


def prepare(bgr: np.ndarray, settings: GeometryGateSettings) -> Prepared:
    """The working and edge images of one BGR uint8 (H, W, 3) image.

    Working image: an image shorter than ``work_long_side`` is upscaled ``upscale`` times, so a 128x72 render's
    corners are located to a fraction of a pixel and a track window spans ten source pixels; a camera is halved
    (pixel averaging, OpenCV's fast path) while it stays at least that long, so 1920x1080 works at 960x540, a
    working pixel being two source pixels. Edge image: in colour, because a blue facade on green grass can have the
    grass's luma, and a grey edge that faint comes and goes with any re-grading; at the source's own size when that
    is smaller than the working size (upscaling adds no edges, and the radius an edit edge may sit off is then in
    source pixels), else at the working size. In both, thin bright lines (rain streaks, a diffusion model's drizzle)
    are opened away, so they make neither tracks nor edges (at a small size there are none to remove: they blur into
    the picture), and grey levels go to a log scale.
    """
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"expected a BGR uint8 image (H, W, 3), got {bgr.dtype} {bgr.shape}")
    h, w = bgr.shape[:2]
    lut = _log_lut(settings.log_offset)
    colour = bgr
    if max(h, w) >= settings.work_long_side:
        while max(colour.shape[:2]) >= 2 * settings.work_long_side:
            colour = cv2.resize(colour, (colour.shape[1] // 2, colour.shape[0] // 2), interpolation=cv2.INTER_AREA)
        scale = colour.shape[1] / w
        grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    else:
        scale = float(settings.upscale)
        grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        if settings.upscale > 1:
            grey = cv2.resize(grey, (w * settings.upscale, h * settings.upscale), interpolation=cv2.INTER_CUBIC)
    grey = cv2.morphologyEx(grey, cv2.MORPH_OPEN, _disc(settings.streak_width_px))
    k = settings.streak_width_px if colour.shape[:2] == grey.shape else int(round(
        settings.streak_width_px * max(colour.shape[:2]) / max(grey.shape)))  # the same width in source pixels
    if k >= 3:
        colour = cv2.morphologyEx(colour, cv2.MORPH_OPEN, _disc(k))
    return Prepared(cv2.LUT(grey, lut), cv2.LUT(colour, lut), scale)


def _disc(diameter: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))


def tracks(shape: tuple[int, ...], settings: GeometryGateSettings) -> bool:
    """Whether the motion check of an image this shape tracks corners (a render) or matches ORB features (a camera)."""
    return max(shape[:2]) < settings.track_below_px


def tracking_image(grey: np.ndarray, scale: float, settings: GeometryGateSettings) -> np.ndarray:
    """A log-grey working image (``Prepared.work``) less its local mean, over its local contrast: what is tracked.

    Lucas-Kanade matches grey levels, and an edit re-lights the scene: a dusk scales contrast, a fog veil lifts and
    flattens it towards the horizon, a wet road darkens. Removing the local mean and dividing by the local spread
    (both Gaussian-weighted over ``contrast_sigma_px``) leaves the structure's shape, the same under any smooth change
    of brightness and contrast, so an honest edit's corners are tracked where they are. The small constant under the
    spread keeps flat faces flat instead of amplifying their noise into texture.
    """
    sigma = settings.contrast_sigma_px * max(scale, 1.0)
    f = grey.astype(np.float32)
    detail = f - cv2.GaussianBlur(f, (0, 0), sigma)
    spread = np.sqrt(cv2.GaussianBlur(detail * detail, (0, 0), sigma)) + 2.0
    return cv2.convertScaleAbs(detail / spread, alpha=40.0, beta=128.0)


def source_corners(work: np.ndarray, scale: float, settings: GeometryGateSettings) -> np.ndarray:
    """(N, 1, 2) float32 Shi-Tomasi corners of a source's tracking image (``tracking_image``), working pixels."""
    spacing = max(3.0, settings.corner_spacing_px * scale)
    corners = cv2.goodFeaturesToTrack(work, maxCorners=settings.max_corners, qualityLevel=settings.corner_quality,
                                      minDistance=spacing, blockSize=5)
    return np.zeros((0, 1, 2), np.float32) if corners is None else corners.astype(np.float32)


def _track(a: np.ndarray, b: np.ndarray, points: np.ndarray, settings: GeometryGateSettings
           ) -> tuple[np.ndarray, np.ndarray]:
    window = (settings.track_window_px, settings.track_window_px)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    moved, status, _ = cv2.calcOpticalFlowPyrLK(a, b, points, None, winSize=window, maxLevel=settings.pyramid_levels,
                                                criteria=criteria, minEigThreshold=settings.min_eigen)
    return moved, status.ravel() == 1


def track_similarity(source: np.ndarray, corners: np.ndarray, edit: np.ndarray, scale: float,
                     settings: GeometryGateSettings) -> tuple[np.ndarray | None, int, int]:
    """(2x3 similarity from working source to working edit pixels or None, tracks, RANSAC inliers): the source's
    ``corners`` tracked from its working image into the edit's; ``scale`` is working pixels per source pixel.

    Each corner is tracked forward into the edit and its track back into the source; one that does not come back
    where it started (within ``roundtrip_px``) followed something else, a shadow's edge sliding along a wall or a
    corner the edit erased, and is dropped before the fit.
    """
    if len(corners) < 3:
        return None, 0, 0
    forward, ok = _track(source, edit, corners, settings)
    back, ok_back = _track(edit, source, forward, settings)
    roundtrip = np.linalg.norm((back - corners).reshape(-1, 2), axis=1)
    kept = ok & ok_back & (roundtrip <= max(settings.roundtrip_px, settings.roundtrip_source_px * scale))
    return _ransac_similarity(corners.reshape(-1, 2)[kept], forward.reshape(-1, 2)[kept], scale, settings)


def _ransac_similarity(a: np.ndarray, b: np.ndarray, scale: float, settings: GeometryGateSettings
                       ) -> tuple[np.ndarray | None, int, int]:
    """(similarity or None, correspondences, RANSAC inliers) of source points ``a`` and their edit points ``b``
    (working pixels); fewer than ``min_matches`` correspondences fit nothing."""
    if len(a) < settings.min_matches:
        return None, len(a), 0
    threshold = max(settings.ransac_px, settings.ransac_source_px * scale)
    matrix, inliers = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                                  maxIters=2000, confidence=0.995, refineIters=10)
    if matrix is None or inliers is None:
        return None, len(a), 0
    return matrix, len(a), int(inliers.sum())


def feature_image(work: np.ndarray, settings: GeometryGateSettings) -> np.ndarray:
    """A working image (``Prepared.work``), stretched to full range, less its smooth shading: what ORB sees.

    ORB's binary tests compare pixel pairs across a 31-pixel patch; on the flat faces of a render most pairs differ by
    a grey level or two, so any smooth change of light over the patch (a fog veil thickening towards the horizon, a
    sky gradient, a wet road's darkening) flips them and the descriptors stop matching. Subtracting a blur keeps
    corners and fine texture (sensor and JPEG noise included, which a colour edit keeps in place) and removes the
    shading, so an edit that only re-lights the scene keeps its features. Measured on 24 world cameras x 6 presets
    at 1920x1080: classical rain edits left with under 12 inliers fell from 42% to 6%, dusk from 24% to 4%.
    """
    f = cv2.normalize(work, None, 0, 255, cv2.NORM_MINMAX).astype(np.float32)
    detail = f - cv2.GaussianBlur(f, (0, 0), settings.shading_sigma_px)
    return cv2.convertScaleAbs(detail, alpha=settings.detail_gain, beta=128.0)


@dataclass(frozen=True, slots=True)
class Features:
    """ORB keypoints of one feature image: positions (N, 2) float32 working pixels and descriptors (N, 32) uint8."""

    points: np.ndarray
    descriptors: np.ndarray | None
    diagonal: float  # of the feature image, working pixels


def orb_features(image: np.ndarray, settings: GeometryGateSettings) -> Features:
    """The ORB features of a feature image (``feature_image``)."""
    orb = cv2.ORB_create(nfeatures=settings.orb_features, fastThreshold=settings.orb_fast_threshold)
    keypoints, descriptors = orb.detectAndCompute(image, None)
    points = np.float32([k.pt for k in keypoints]).reshape(-1, 2)
    return Features(points, descriptors, float(np.hypot(*image.shape)))


def _window_knn(src: Features, dst: Features, radius: float) -> list[list[cv2.DMatch]]:
    """Each source feature's two nearest edit features (Hamming) among those within ``radius`` across and down.

    One masked match over every (source, edit) pair builds an S x D mask; the window is narrow, so the image is cut
    into vertical strips ``radius`` wide and each strip's source features are matched against the edit features of
    it and its two neighbours only: the same candidates in the same order, so the same matches, on a few percent of
    the pairs."""
    ps, pd = src.points, dst.points
    width = max(radius, 1.0)
    strip_s, strip_d = np.floor(ps[:, 0] / width).astype(int), np.floor(pd[:, 0] / width).astype(int)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    out: list[list[cv2.DMatch]] = [[] for _ in range(len(ps))]
    for k in np.unique(strip_s):
        query = np.flatnonzero(strip_s == k)
        train = np.flatnonzero(np.abs(strip_d - k) <= 1)  # ascending: ties fall to the lower index, as in one match
        if not len(train):
            continue
        window = ((np.abs(ps[query, None, 0] - pd[None, train, 0]) <= radius)
                  & (np.abs(ps[query, None, 1] - pd[None, train, 1]) <= radius)).view(np.uint8)
        for q, pair in zip(query, matcher.knnMatch(src.descriptors[query], dst.descriptors[train], k=2, mask=window)):
            out[q] = [cv2.DMatch(int(q), int(train[m.trainIdx]), m.distance) for m in pair]
    return out


def fit_similarity(src: Features, dst: Features, scale: float, settings: GeometryGateSettings
                   ) -> tuple[np.ndarray | None, int, int]:
    """(2x3 similarity from working source to working edit pixels or None, matches, RANSAC inliers) of two images'
    features; ``scale`` is working pixels per source pixel (the RANSAC threshold is partly in source pixels)."""
    if src.descriptors is None or dst.descriptors is None or len(src.points) < 2 or len(dst.points) < 2:
        return None, 0, 0
    # Guided matching: an edit the gate could keep moves nothing by more than a few pixels, so a source feature is
    # only compared with edit features within ``search_frac`` of the diagonal. Flat renders repeat the same corner
    # (lane dashes, box edges) across the image, and without the window the ratio test discards all of them. Motion
    # beyond the window leaves too few matches, which fails as it should.
    ps, pd = src.points, dst.points  # (S, 2), (D, 2)
    radius = settings.search_frac * src.diagonal
    good = [p[0] for p in _window_knn(src, dst, radius)
            if len(p) == 1 or (len(p) == 2 and p[0].distance < settings.ratio * p[1].distance)]
    # one source feature per edit feature (the closest): otherwise a cluster of edit corners (a glint) collects many
    # source matches, and a similarity of scale zero that maps them all onto it wins the RANSAC vote
    best: dict[int, cv2.DMatch] = {}
    for m in good:
        if m.trainIdx not in best or m.distance < best[m.trainIdx].distance:
            best[m.trainIdx] = m
    good = sorted(best.values(), key=lambda m: m.queryIdx)
    return _ransac_similarity(ps[[m.queryIdx for m in good]].reshape(-1, 2), pd[[m.trainIdx for m in good]]
                              .reshape(-1, 2), scale, settings)


def corner_shift(matrix: np.ndarray, width: int, height: int, scale: float) -> float:
    """Largest displacement of the source's four corners under ``matrix`` (working pixels), in source pixels."""
    corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], np.float64) * scale
    moved = corners @ matrix[:, :2].T + matrix[:, 2]
    return float(np.linalg.norm(moved - corners, axis=1).max() / scale)


def edge_map(image: np.ndarray, settings: GeometryGateSettings, contrast: float = 1.0) -> np.ndarray:
    """(h, w) int8 Canny edges of a ``Prepared.edges`` image, lightly blurred: each edge pixel holds its gradient's
    orientation bin (0 .. ``orientation_bins`` - 1 over 180 degrees, from the strongest channel), others -1.
    ``contrast`` scales the thresholds."""
    blurred = cv2.GaussianBlur(image, (0, 0), 1.0)
    lo, hi = settings.canny
    ys, xs = np.nonzero(cv2.Canny(blurred, lo * contrast, hi * contrast, L2gradient=True))
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0)[ys, xs]  # (E, 3)
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1)[ys, xs]
    strongest = (gx * gx + gy * gy).argmax(1)[:, None]
    angle = np.arctan2(np.take_along_axis(gy, strongest, 1), np.take_along_axis(gx, strongest, 1))[:, 0] % np.pi
    bins = settings.orientation_bins
    out = np.full(image.shape[:2], -1, np.int8)
    out[ys, xs] = np.round(angle * bins / np.pi).astype(np.int8) % bins
    return out


def _tiles(shape: tuple[int, int], settings: GeometryGateSettings) -> list[tuple[slice, slice]]:
    """(rows, columns) slices of the recall grid's tiles, row-major."""
    h, w = shape
    cols, rows = settings.tiles
    ys = np.linspace(0, h, rows + 1).round().astype(int)
    xs = np.linspace(0, w, cols + 1).round().astype(int)
    return [(slice(y0, y1), slice(x0, x1)) for y0, y1 in zip(ys[:-1], ys[1:]) for x0, x1 in zip(xs[:-1], xs[1:])]


def source_tile_edges(source_bgr: np.ndarray, settings: GeometryGateSettings | None = None) -> np.ndarray:
    """(rows, columns) int: the source edge pixels the recall check counts in each tile."""
    settings = settings or GeometryGateSettings()
    edges = edge_map(prepare(source_bgr, settings).edges, settings)
    counts = [int((edges[tile] >= 0).sum()) for tile in _tiles(edges.shape, settings)]
    return np.array(counts).reshape(settings.tiles[1], settings.tiles[0])


def tile_recalls(source_edges: np.ndarray, edited_edges: np.ndarray, settings: GeometryGateSettings) -> list[float]:
    """Recall of each tile that holds enough source edges, row-major (both maps from ``edge_map``).

    A source edge pixel is kept when the edit has an edge within ``edge_radius_px`` running the same way (its
    orientation bin or a neighbouring one): the edges of a pasted object that merely cross the source's structure
    do not stand in for it.
    """
    bins = settings.orientation_bins
    disc = _disc(2 * settings.edge_radius_px + 1)
    near = [cv2.dilate((edited_edges == b).astype(np.uint8), disc) > 0 for b in range(bins)]
    found = np.zeros(source_edges.shape, bool)
    for b in range(bins):
        found |= (source_edges == b) & (near[(b - 1) % bins] | near[b] | near[(b + 1) % bins])
    edges = source_edges >= 0
    recalls = []
    for rows, cols in _tiles(source_edges.shape, settings):
        total = int(edges[rows, cols].sum())
        if total >= max(3.0, settings.min_tile_edges * (cols.stop - cols.start)):
            recalls.append(int(found[rows, cols].sum()) / total)
    return recalls


@dataclass(frozen=True, slots=True)
class GateReference:
    """What the gate needs of a source image, computed once: every condition and retry of that camera is checked
    against the same corners or features and the same edges (the source side is half of the gate's work)."""

    shape: tuple[int, ...]  # the source's (H, W, 3)
    scale: float  # working pixels per source pixel
    edges: np.ndarray  # ``edge_map`` of the source's edge image
    motion_image: np.ndarray | None = None  # a render's ``tracking_image`` ...
    corners: np.ndarray | None = None  # ... and its (N, 1, 2) corners (``source_corners``)
    features: Features | None = None  # a camera's ORB features


def reference(source_bgr: np.ndarray, settings: GeometryGateSettings | None = None) -> GateReference:
    """The gate's view of one source image (BGR uint8 (H, W, 3)), for ``check_against``."""
    settings = settings or GeometryGateSettings()
    src = prepare(source_bgr, settings)
    edges = edge_map(src.edges, settings)
    if tracks(source_bgr.shape, settings):
        image = tracking_image(src.work, src.scale, settings)
        return GateReference(source_bgr.shape, src.scale, edges, image, source_corners(image, src.scale, settings))
    return GateReference(source_bgr.shape, src.scale, edges,
                         features=orb_features(feature_image(src.work, settings), settings))


def check_against(ref: GateReference, edited_bgr: np.ndarray, settings: GeometryGateSettings | None = None) -> GateScores:
    """Whether ``edited_bgr`` keeps the geometry of the source ``ref`` was made from (the same size)."""
    settings = settings or GeometryGateSettings()
    if ref.shape != edited_bgr.shape:
        raise ValueError(f"the edit is {edited_bgr.shape[1::-1]} but the source is {ref.shape[1::-1]}; an "
                         "editor must return images of the source's size")
    h, w = ref.shape[:2]
    dst = prepare(edited_bgr, settings)
    if ref.features is None:
        matrix, n_matches, n_inliers = track_similarity(
            ref.motion_image, ref.corners, tracking_image(dst.work, dst.scale, settings), ref.scale, settings)
    else:
        matrix, n_matches, n_inliers = fit_similarity(
            ref.features, orb_features(feature_image(dst.work, settings), settings), ref.scale, settings)
    shift = corner_shift(matrix, w, h, ref.scale) if matrix is not None else float("inf")
    recalls = tile_recalls(ref.edges, edge_map(dst.edges, settings, settings.edit_contrast), settings)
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


def check_geometry(source_bgr: np.ndarray, edited_bgr: np.ndarray, settings: GeometryGateSettings | None = None) -> GateScores:
    """Whether ``edited_bgr`` keeps the geometry of ``source_bgr`` (both BGR uint8 (H, W, 3), the same size)."""
    return check_against(reference(source_bgr, settings), edited_bgr, settings)
