"""A pinhole renderer of the synthetic world: ground quads and boxes, painter's algorithm.

Each camera uses exactly the intrinsics and extrinsics written into the log
pickle (``clap.navsim.writer.camera_calibration``): camera axes x right, y down,
z forward; ``sensor2lidar`` maps camera to lidar, and the lidar sits at
``LIDAR_TO_EGO`` with no rotation. Every primitive is a planar quad in world
coordinates, so one vectorised transform projects a whole frame's scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from clap.navsim.writer import LIDAR_TO_EGO, camera_calibration
from clap.sim import atmosphere
from clap.sim.atmosphere import Look

NEAR = 0.3  # m: quads are clipped against this plane before projection
_LIGHT = np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87])


@dataclass(frozen=True)
class Camera:
    name: str
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) camera -> ego
    t: np.ndarray  # (3,) camera origin in the ego frame
    width: int
    height: int

    @classmethod
    def from_calibration(cls, name: str, calib: dict, width: int, height: int) -> "Camera":
        # lidar2ego has identity rotation in the rig, so camera -> ego = sensor2lidar then a shift
        return cls(name, np.asarray(calib["cam_intrinsic"]), np.asarray(calib["sensor2lidar_rotation"]),
                   np.asarray(calib["sensor2lidar_translation"]) + LIDAR_TO_EGO, width, height)


def rig(cameras: tuple[str, ...], width: int, height: int) -> list[Camera]:
    return [Camera.from_calibration(c, camera_calibration(c, width, height), width, height) for c in cameras]


def box_quads(x: float, y: float, yaw: float, length: float, width: float, height: float, z0: float = 0.0) -> np.ndarray:
    """(5, 4, 3) world-frame quads of a box's four sides and top (the bottom is never seen)."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    corners = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]]) @ np.array([[c, s], [-s, c]]) + [x, y]
    lo = np.column_stack([corners, np.full(4, z0)])
    hi = np.column_stack([corners, np.full(4, z0 + height)])
    sides = [np.array([lo[i], lo[(i + 1) % 4], hi[(i + 1) % 4], hi[i]]) for i in range(4)]
    return np.stack(sides + [hi])


def _shade(quads: np.ndarray) -> np.ndarray:
    """(P,) brightness factor of each quad from its normal and a fixed sun direction."""
    n = np.cross(quads[:, 1] - quads[:, 0], quads[:, 3] - quads[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    return 0.55 + 0.45 * np.abs(n @ _LIGHT)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (n, 3) to z >= NEAR."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            u = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + u * (b - a))
    return np.array(out)


def render(camera: Camera, ego_pose: np.ndarray, ground: tuple[np.ndarray, np.ndarray],
           solids: tuple[np.ndarray, np.ndarray], sky: tuple[int, int, int], grass: tuple[int, int, int],
           brightness: float = 1.0, paint: tuple[np.ndarray, np.ndarray] | None = None, look: Look | None = None,
           lamps: np.ndarray | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
    """Render one camera image (H, W, 3) uint8 BGR.

    ground: (G, 4, 3) flat quads on z = 0 and (G, 3) colours, drawn first, far to near;
    paint: lines and marks on the ground, drawn over it (as a layer, so depth ties never hide them);
    solids: (S, 4, 3) box faces and (S, 3) colours, drawn last, far to near.
    look: the weather and light (clap.sim.atmosphere; None: the clear day, and ``sky`` is used); it recolours
    quads by their depth and draws rain over the image, drawn from ``rng``; lamps: (S,) lamp kind of each solid
    (atmosphere.lamp_faces), lit under a look.
    """
    h, w = camera.height, camera.width
    horizon = int(round(camera.K[1, 2]))  # cameras have no pitch or roll: the horizon is the principal row
    cam_height = float(camera.t[2])
    if look is None:
        img = np.empty((h, w, 3), dtype=np.uint8)
        img[:horizon] = sky
        img[horizon:] = grass
    else:
        if rng is None:
            raise ValueError("a weather look needs a seeded generator for what it draws over the image")
        img = np.round(atmosphere.background(h, w, horizon, camera.K[1, 1], camera.K[1, 2], cam_height, grass,
                                             look)).astype(np.uint8)
    if lamps is not None and len(lamps) != len(solids[0]):
        raise ValueError(f"lamps names {len(lamps)} solids, the frame has {len(solids[0])}")
    glow = np.zeros((h, w, 3), np.float32) if look is not None and lamps is not None and lamps.any() else None
    x, y, yaw = ego_pose
    c, s = np.cos(yaw), np.sin(yaw)
    world_to_ego = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    to_cam = camera.R.T @ world_to_ego  # (3, 3)
    offset = camera.R.T @ (world_to_ego @ np.array([-x, -y, 0.0]) - camera.t)
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    layers = [(ground[0], ground[1], False)]
    if paint is not None:
        layers.append((paint[0], paint[1], False))
    layers.append((solids[0], solids[1], True))
    for quads, colours, shaded in layers:
        if len(quads) == 0:
            continue
        cam = quads @ to_cam.T + offset  # (P, 4, 3)
        z = cam[..., 2]
        in_front = z > NEAR
        whole = in_front.all(axis=1)
        partial = in_front.any(axis=1) & ~whole
        # project every quad at once; those crossing the near plane are redone after clipping
        zs = np.where(in_front, z, 1.0)
        uv = np.stack([fx * cam[..., 0] / zs + cx, fy * cam[..., 1] / zs + cy], axis=-1)
        on_screen = ((uv[..., 0].max(1) >= 0) & (uv[..., 0].min(1) < w)
                     & (uv[..., 1].max(1) >= 0) & (uv[..., 1].min(1) < h))
        draw = (whole & on_screen) | partial
        if not draw.any():
            continue
        idx = np.flatnonzero(draw)
        idx = idx[np.argsort(-z[idx].mean(axis=1), kind="stable")]  # painter's order: far to near
        cols = np.asarray(colours, dtype=np.float64)
        if shaded:
            cols = cols * _shade(quads)[:, None]
        glow_list = None
        if look is not None:
            depth = np.maximum(z.mean(axis=1), NEAR)  # (P,) each quad's own depth sets its fog and wetness
            cols = atmosphere.surface_colours(cols, depth, look, ground=not shaded, cam_height=cam_height)
            if shaded and lamps is not None:
                lit = lamps > 0
                emitted = atmosphere.lamp_through_fog(atmosphere.lamp_colours(lamps, look), depth, look)
                cols = np.where(lit[:, None], emitted, cols)
                if glow is not None:
                    glow_list = np.where(lit[:, None], emitted, 0.0).tolist()
        col_list = cols.tolist()
        pts_all = (np.clip(uv, -1e5, 1e5) * 16.0).round().astype(np.int32)  # 4 bits of sub-pixel precision
        for k in idx.tolist():
            if partial[k]:
                poly = _clip_near(cam[k])
                if len(poly) < 3:
                    continue
                u = fx * poly[:, 0] / poly[:, 2] + cx
                v = fy * poly[:, 1] / poly[:, 2] + cy
                if u.max() < 0 or u.min() >= w or v.max() < 0 or v.min() >= h:
                    continue
                pts = (np.clip(np.column_stack([u, v]), -1e5, 1e5) * 16.0).round().astype(np.int32)
            else:
                pts = pts_all[k]
            cv2.fillPoly(img, [pts], col_list[k], lineType=cv2.LINE_AA, shift=4)
            if glow_list is not None:  # the same painter's order, so a nearer face hides a lamp's glow too
                cv2.fillPoly(glow, [pts], glow_list[k], lineType=cv2.LINE_AA, shift=4)
    if look is not None:
        img = atmosphere.finish(img, glow, horizon, look, rng)
    if brightness != 1.0:
        img = cv2.convertScaleAbs(img, alpha=brightness)
    return img
