"""A coarse spinning lidar over the synthetic world, and the ``.pcd`` bytes of its sweep.

The sweep sees what the cameras see: rays are cast against the same ground plane (road quads, paint, grass to
the horizon) and box faces the renderer draws, so a NAVSIM consumer that reads lidar (the devkit's SceneLoader
loads it by default) finds points where the images show surfaces. The sensor is a 32-ring, 3-degree spinning
pattern (3840 rays, about 3500 returns, 50 kB a frame) out to 60 m, at ``LIDAR_TO_EGO`` in the ego frame with no
rotation; points are in that lidar frame. No noise is added: a sweep is a pure function of the frame, like its
images.
"""

from __future__ import annotations

import cv2
import numpy as np

from clap.navsim.pcd import FIELDS, POINT_DTYPE
from clap.navsim.writer import LIDAR_TO_EGO

RING_ELEVATION = np.radians(np.linspace(-25.0, 10.0, 32))  # (32,) laser elevations, like a 32-beam roof unit
AZIMUTH_STEP = np.radians(3.0)
AZIMUTH = -np.pi + (np.arange(round(2 * np.pi / AZIMUTH_STEP)) + 0.5) * AZIMUTH_STEP  # (120,) ray azimuths
MAX_RANGE = 60.0  # m
HEIGHT = float(LIDAR_TO_EGO[2])  # the lidar above the ground plane (the ego frame's z = 0 is the road)
CELL = 0.25  # m: resolution of the ground reflectivity map
_LUMA = np.array([0.114, 0.587, 0.299])  # BGR -> brightness, standing in for a surface's reflectivity


def _directions() -> np.ndarray:
    """(R, A, 3) unit ray directions in the lidar frame (x forward, y left, z up)."""
    el, az = np.meshgrid(RING_ELEVATION, AZIMUTH, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


DIRECTIONS = _directions()
# every downward ray meets the flat ground at the same range in every frame: only boxes can cut it short
GROUND_RANGE = np.where(RING_ELEVATION < 0, HEIGHT / np.maximum(-np.sin(RING_ELEVATION), 1e-9), np.inf)  # (R,)


def _to_lidar(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) rotation and (3,) origin such that ``(p - origin) @ rotation`` is a world point in the lidar frame."""
    x, y, yaw = (float(v) for v in pose)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # ego -> world
    return rot, np.array([x, y, 0.0]) + rot @ LIDAR_TO_EGO


def _candidate_rays(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays that can meet each quad: (K,) quad index, (K,) ring and (K,) azimuth column.

    A straight edge sweeps azimuth monotonically, so a quad's azimuth span is that of its corners; a quad wider than
    half a turn as seen from the sensor takes every column. Elevation is bounded from the quad's height range and a
    bound on its horizontal distance (its bounding sphere), which rules out most rings for a low, distant box.
    """
    az = np.arctan2(quads[..., 1], quads[..., 0])  # (Q, 4)
    centre = quads.mean(axis=1)
    mid = np.arctan2(centre[:, 1], centre[:, 0])
    rel = np.angle(np.exp(1j * (az - mid[:, None])))
    lo, hi = mid + rel.min(axis=1), mid + rel.max(axis=1)
    wide = (hi - lo) > np.pi * 0.9
    first = np.ceil((lo + np.pi) / AZIMUTH_STEP - 0.5).astype(np.int64)
    last = np.floor((hi + np.pi) / AZIMUTH_STEP - 0.5).astype(np.int64)
    first[wide], last[wide] = 0, len(AZIMUTH) - 1
    n_col = np.maximum(last - first + 1, 0)
    radius = np.linalg.norm(quads[..., :2] - centre[:, None, :2], axis=-1).max(axis=1)
    near = np.maximum(np.linalg.norm(centre[:, :2], axis=1) - radius, 1e-3)
    far = near + 2 * radius
    z_lo, z_hi = quads[..., 2].min(axis=1), quads[..., 2].max(axis=1)
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, near, far))
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, near, far))
    ring_first = np.searchsorted(RING_ELEVATION, el_lo - 1e-9)
    n_ring = np.maximum(np.searchsorted(RING_ELEVATION, el_hi + 1e-9) - ring_first, 0)
    count = n_col * n_ring
    quad = np.repeat(np.arange(len(quads)), count)
    m = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)  # index within the quad's block
    ring = ring_first[quad] + m % n_ring[quad]
    column = (first[quad] + m // n_ring[quad]) % len(AZIMUTH)
    return quad, ring, column


def _hit_solids(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest box-face hit of every ray: (R, A) range (inf: none), (R, A) quad index (-1: none), and the (Q, 3)
    unit normal of each quad.

    Box faces are rectangles (clap.sim.render.box_quads), so a hit is inside when its coordinates along the two
    edges from corner 0 both lie in [0, 1] (solved for a parallelogram, which covers them).
    """
    n_ring, n_az = DIRECTIONS.shape[:2]
    best = np.full(n_ring * n_az, np.inf)
    which = np.full(n_ring * n_az, -1)
    p0 = quads[:, 0]
    e1, e3 = quads[:, 1] - p0, quads[:, 3] - p0  # (Q, 3) the two edges from corner 0
    normal = np.cross(e1, e3)
    plane = np.einsum("qc,qc->q", p0, normal)
    # a ray meets a box's near faces first, so only faces the sensor sees from outside can be nearest: box_quads
    # winds every face so that (p1 - p0) x (p3 - p0) points into the box, here away from the sensor
    facing = np.flatnonzero(plane > 0)
    if len(facing):
        quad, ring, column = _candidate_rays(quads[facing])
        quad = facing[quad]
        a, b, c = (np.einsum("qc,qc->q", e1, e1), np.einsum("qc,qc->q", e1, e3), np.einsum("qc,qc->q", e3, e3))
        det = a * c - b * b
        d = DIRECTIONS[ring, column]  # (K, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = plane[quad] / np.einsum("kc,kc->k", d, normal[quad])
            w = t[:, None] * d - p0[quad]  # the hit, from corner 0
            r1, r3 = np.einsum("kc,kc->k", w, e1[quad]), np.einsum("kc,kc->k", w, e3[quad])
            u = (c[quad] * r1 - b[quad] * r3) / det[quad]
            v = (a[quad] * r3 - b[quad] * r1) / det[quad]
        eps = 1e-9
        ok = (t > 0.05) & (t <= MAX_RANGE) & (u >= -eps) & (u <= 1 + eps) & (v >= -eps) & (v <= 1 + eps)
        ray, rng, q = ring[ok] * n_az + column[ok], t[ok], quad[ok]
        np.minimum.at(best, ray, rng)
        nearest = rng == best[ray]
        which[ray[nearest]] = q[nearest]
    unit = normal / (np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12)
    return best.reshape(n_ring, n_az), which.reshape(n_ring, n_az), unit


def _ground_reflectivity(layers: list[tuple[np.ndarray, np.ndarray]], grass: tuple[int, int, int]) -> np.ndarray:
    """(M, M) top-down map of ground brightness around the sensor (lidar-frame x, y), later layers painted over."""
    size = int(round(2 * MAX_RANGE / CELL))
    grid = np.full((size, size), float(np.dot(grass, _LUMA)), np.float32)
    for quads, colours in layers:
        if len(quads) == 0:
            continue
        pix = ((quads[..., :2] + MAX_RANGE) / CELL * 16.0).round().astype(np.int32)  # column = x, row = y
        values = np.asarray(colours, np.float64) @ _LUMA
        for value in np.unique(values):  # one call per brightness: a layer holds a handful
            cv2.fillPoly(grid, list(pix[values == value]), float(value), shift=4)
    return grid


# no quad here is wider than this (a crossing road is 27 m across, a building side 12 x 16 m): a quad whose first
# corner is farther than MAX_RANGE + this from the sensor holds no point in range
_QUAD_REACH = 30.0


def _near(quads: np.ndarray, colours: np.ndarray, rot: np.ndarray, origin: np.ndarray,
          reach: float) -> tuple[np.ndarray, np.ndarray]:
    """The world quads that may hold a point within ``reach`` of the sensor, in the lidar frame."""
    if len(quads) == 0:
        return quads, np.asarray(colours)
    corner = quads[:, 0, :2] - origin[:2]
    rough = np.einsum("kc,kc->k", corner, corner) < (reach + _QUAD_REACH) ** 2
    local = (quads[rough] - origin) @ rot
    colours = np.asarray(colours)[rough]
    centre = local.mean(axis=1)
    radius = np.linalg.norm(local - centre[:, None], axis=-1).max(axis=1)
    keep = np.linalg.norm(centre, axis=1) - radius < reach
    return local[keep], colours[keep]


def scan(pose: np.ndarray, ground: tuple[np.ndarray, np.ndarray], paint: tuple[np.ndarray, np.ndarray],
         solids: tuple[np.ndarray, np.ndarray], grass: tuple[int, int, int]) -> np.ndarray:
    """One sweep from the ego pose (global x, y, yaw): (N, 6) float32 rows of FIELDS, lidar frame.

    ground, paint: (G, 4, 3) flat world quads on z = 0 and their BGR colours (grass fills the rest of the plane);
    solids: (S, 4, 3) world box faces and colours. Intensity is the hit surface's brightness (0-255) dimmed by the
    incidence angle; ring counts lasers from the lowest; lidar_info is 0 (one sensor).
    """
    rot, origin = _to_lidar(pose)
    faces, face_colours = _near(solids[0], solids[1], rot, origin, MAX_RANGE)
    box_range, box_quad, normals = _hit_solids(faces)
    ground_range = np.broadcast_to(GROUND_RANGE[:, None], box_range.shape)
    on_box = box_range < ground_range
    rng = np.where(on_box, box_range, ground_range)
    keep = rng <= MAX_RANGE
    ring, col = np.nonzero(keep)
    d = DIRECTIONS[ring, col]
    points = rng[ring, col, None] * d
    boxed = on_box[ring, col]
    intensity = np.empty(len(ring))
    if boxed.any():
        q = box_quad[ring[boxed], col[boxed]]
        incidence = np.abs(np.einsum("kc,kc->k", normals[q], d[boxed]))
        intensity[boxed] = (np.asarray(face_colours, np.float64) @ _LUMA)[q] * (0.5 + 0.5 * incidence)
    flat = ~boxed
    if flat.any():
        points[flat, 2] = -HEIGHT  # exactly on the plane, whatever the rounding of range * direction
        grid = _ground_reflectivity([_near(*ground, rot, origin, MAX_RANGE), _near(*paint, rot, origin, MAX_RANGE)],
                                    grass)
        cell = np.clip(((points[flat, :2] + MAX_RANGE) / CELL).astype(np.int64), 0, grid.shape[0] - 1)
        incidence = -d[flat, 2]  # the ground's normal is +z
        intensity[flat] = grid[cell[:, 1], cell[:, 0]] * (0.5 + 0.5 * incidence)
    out = np.zeros((len(ring), len(FIELDS)), np.float32)
    out[:, :3] = points
    out[:, 3] = np.clip(np.round(intensity), 0, 255)
    out[:, 4] = ring
    return out


def pcd_bytes(points: np.ndarray) -> bytes:
    """A binary ``.pcd`` (the layout clap.navsim.pcd documents) of (N, 6) rows of FIELDS."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != len(FIELDS):
        raise ValueError(f"expected (N, {len(FIELDS)}) points ({' '.join(FIELDS)}), got {points.shape}")
    n = len(points)
    header = ("# .PCD v0.7 - Point Cloud Data file format\n"
              "VERSION 0.7\n"
              f"FIELDS {' '.join(FIELDS)}\n"
              f"SIZE {' '.join(str(POINT_DTYPE[f].itemsize) for f in FIELDS)}\n"
              f"TYPE {' '.join('F' if POINT_DTYPE[f].kind == 'f' else 'U' for f in FIELDS)}\n"
              f"COUNT {' '.join(['1'] * len(FIELDS))}\n"
              f"WIDTH {n}\n"
              "HEIGHT 1\n"
              "VIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {n}\n"
              "DATA binary\n")
    records = np.empty(n, POINT_DTYPE)
    for i, field in enumerate(FIELDS):
        column = points[:, i]
        whole_bytes = (column >= 0) & (column <= 255) & (column == np.round(column))
        if POINT_DTYPE[field].kind == "u" and not whole_bytes.all():
            raise ValueError(f"{field} must hold whole numbers 0..255 (a byte in the .pcd), got {column.min()}.."
                             f"{column.max()}")
        records[field] = column
    return header.encode("ascii") + records.tobytes()
