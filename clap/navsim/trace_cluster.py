"""The ``trace-cluster`` roadblock strategy: road pieces found by clustering GPS traces, no map.

The paper's third roadblock instantiation is an unsupervised cluster of GPS traces by position and heading. Here a
frame is the point (x, y, s cos h, s sin h) with s = ``heading_scale_m``: opposite directions of one road lie 2s apart
and a crossing road's s*sqrt(2), while frames of one lane are ~0.5 s of driving apart (<= 7 m at 14 m/s).

Method (``fit_trace_clusters``), chosen by measurement (docs/ingestion.md, "trace-cluster"):
1. Thin the frames to one point per feature-space cell of ``cell_m`` (the mean of its frames), so a road counts
   by its length, not by how often or how slowly it was driven (stop lines, slow zones and roadblocks shared by two
   logs hold several times the frames of the rest).
2. Link cells closer than ``link_radius_m`` (scikit-learn's radius_neighbors_graph) and take the minimum spanning
   forest (scipy.sparse.csgraph, which scikit-learn depends on): one tree per connected road, opposite directions
   and crossing roads in separate trees because their headings keep them further apart than the link radius.
3. Measure each tree along the road (edge lengths in x, y only, so a bend's heading change does not lengthen it),
   from one end of its longest path, and cut it into round(length / ``extent_m``) bands of equal length; a band
   that a junction splits becomes one cluster per connected part. The centroids are the band's cell means.

Why not plain KMeans or agglomerative clustering: on the same thinned points and with the cluster count this tree
length gives (it hit the geofence's roadblock count on every world measured), KMeans (10 restarts, seeds 0-4) gave an
adjusted Rand index of 0.57-0.89 against the world's geofence and Ward linkage with the link graph as connectivity
0.56-0.83 (cells of 3, 5 and 8 m), on the tiny world (seed 3) and the demo worlds (seeds 0-2), each on trainval and on
all splits: both cut the road into unequal pieces (two centroids on one roadblock, one across two) and move with the
seed. The cut along the tree has no random step and gave 0.94-0.97 on the same eight fits (0.92-0.99 over heading
scales 10-45 m, cells 3-8 m and link radii 15-25 m). Its agreement is this high partly because the synthetic traces
begin and end on roadblock borders, so equal cuts from a road's end fall near the borders; on real logs the pieces
are ~``extent_m`` long but their borders are wherever the cut puts them.

Assignment (``TraceClusterModel.assign``): the nearest centroid in the same feature space, or None when it is
farther than ``radius_m`` (a piece's ends are ~extent/2 from its centroid). Ingestion uses it through
``TraceClusterStrategy``; it needs only numpy, so scikit-learn is imported by the fit alone.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from clap.errors import ClapError, InputFormatError
from clap.navsim.writer import atomic_write_bytes

if TYPE_CHECKING:
    from clap.catalog import Catalog

FORMAT = "clap-trace-clusters"
FORMAT_VERSION = 1


@dataclass(frozen=True, slots=True)
class TraceClusterSettings:
    extent_m: float = 90.0  # length of a road piece along the road: the world's roadblock (clap/sim/scenarios.py)
    heading_scale_m: float = 25.0  # heading enters as (cos, sin) x this: opposite directions 2x apart
    cell_m: float = 5.0  # traces are thinned to one point per feature-space cell of this side
    link_radius_m: float = 25.0  # cells closer than this (feature space) are on one road
    radius_m: float = 60.0  # assign: a frame farther than this from every centroid (feature space) gets None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ClapError(f"trace-cluster setting {f.name} = {value!r} must be a positive number of metres")
        if self.link_radius_m < 2 * self.cell_m:
            # the centres of two touching 4-D cells can lie up to 2 cells apart
            raise ClapError(f"link_radius_m {self.link_radius_m} must be at least twice cell_m {self.cell_m}, "
                            "or frames of one road do not link")
        if self.link_radius_m >= 2 * self.heading_scale_m:
            raise ClapError(f"link_radius_m {self.link_radius_m} must stay below 2 x heading_scale_m "
                            f"{self.heading_scale_m}, or the two directions of one road link into one cluster")

    @classmethod
    def from_dict(cls, data: dict, source: str) -> "TraceClusterSettings":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputFormatError(f"{source}: unknown trace-cluster settings {unknown}; expected {sorted(known)}")
        return cls(**data)


def _features(x: np.ndarray, y: np.ndarray, heading: np.ndarray, heading_scale: float) -> np.ndarray:
    """(N, 4): x, y, s cos h, s sin h; global metres."""
    return np.column_stack([x, y, heading_scale * np.cos(heading), heading_scale * np.sin(heading)])


def _frames_arrays(x, y, heading, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arrays = []
    for name, values in (("x", x), ("y", y), ("heading", heading)):
        a = np.asarray(values, dtype=np.float64)
        if a.ndim != 1:
            raise ClapError(f"{what}: {name} must be one value per frame, got shape {a.shape}")
        if not np.isfinite(a).all():
            bad = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ClapError(f"{what}: {name} of frame {bad} is {a[bad]}; expected a finite number")
        arrays.append(a)
    if not len(arrays[0]) == len(arrays[1]) == len(arrays[2]):
        sizes = [len(a) for a in arrays]
        raise ClapError(f"{what}: x, y and heading have {sizes[0]}, {sizes[1]} and {sizes[2]} values; "
                        "expected one each per frame")
    return arrays[0], arrays[1], arrays[2]


@dataclass(frozen=True, slots=True)
class TraceClusterModel:
    """Fitted road pieces: what assignment needs, saved as JSON."""

    settings: TraceClusterSettings
    ids: tuple[str, ...]  # (K,) roadblock key of each cluster
    centroids: np.ndarray  # (K, 4): x, y, s cos h, s sin h; global metres, s = settings.heading_scale_m
    n_frames: int  # frames it was fitted on
    n_cells: int  # thinned points (step 1)

    def __post_init__(self) -> None:
        centroids = np.array(self.centroids, dtype=np.float64)
        if centroids.ndim != 2 or centroids.shape[1] != 4 or len(centroids) == 0:
            raise ValueError(f"centroids must be (K, 4) with K >= 1, got shape {centroids.shape}")
        if not np.isfinite(centroids).all():
            raise ValueError("centroids must be finite")
        if len(self.ids) != len(centroids) or len(set(self.ids)) != len(self.ids):
            raise ValueError(f"ids must be {len(centroids)} distinct keys, one per centroid")
        centroids.flags.writeable = False
        object.__setattr__(self, "centroids", centroids)
        object.__setattr__(self, "ids", tuple(str(i) for i in self.ids))

    @property
    def n_clusters(self) -> int:
        return len(self.ids)

    def assign(self, x, y, heading) -> list[str | None]:
        """Each frame's nearest cluster, or None when it is farther than ``settings.radius_m`` from every centroid."""
        x, y, heading = _frames_arrays(x, y, heading, "trace-cluster assignment")
        points = _features(x, y, heading, self.settings.heading_scale_m)
        out: list[str | None] = []
        for start in range(0, len(points), 4096):  # (chunk, K) distances at a time
            d2 = ((points[start:start + 4096, None, :] - self.centroids[None]) ** 2).sum(-1)
            nearest = d2.argmin(1)
            near = d2[np.arange(len(nearest)), nearest] <= self.settings.radius_m ** 2
            out += [self.ids[k] if ok else None for k, ok in zip(nearest.tolist(), near.tolist())]
        return out

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, "version": FORMAT_VERSION, "settings": asdict(self.settings),
                           "n_frames": self.n_frames, "n_cells": self.n_cells, "ids": list(self.ids),
                           "centroids": self.centroids.tolist()}, allow_nan=False)

    def save(self, path: str | Path) -> Path:
        """Write the model as JSON, atomically (a reader never sees half a file)."""
        path = Path(path)
        atomic_write_bytes(path, self.to_json().encode())
        return path

    @classmethod
    def from_json(cls, text: str | bytes, source: str) -> "TraceClusterModel":
        try:
            doc = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputFormatError(f"{source}: not valid JSON ({exc}); expected a trace-cluster model "
                                   "(clap navsim fit-traces)") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InputFormatError(f"{source}: not a trace-cluster model (no \"format\": \"{FORMAT}\"); "
                                   "write one with clap navsim fit-traces")
        if doc.get("version") != FORMAT_VERSION:
            raise InputFormatError(f"{source}: trace-cluster model version {doc.get('version')!r}; this clap reads "
                                   f"version {FORMAT_VERSION}")
        missing = sorted({"settings", "ids", "centroids", "n_frames", "n_cells"} - set(doc))
        if missing:
            raise InputFormatError(f"{source}: trace-cluster model lacks {missing}")
        if not isinstance(doc["settings"], dict):
            raise InputFormatError(f"{source}: trace-cluster settings must be an object")
        try:
            settings = TraceClusterSettings.from_dict(doc["settings"], source)
            return cls(settings, tuple(doc["ids"]), np.asarray(doc["centroids"], dtype=np.float64),
                       int(doc["n_frames"]), int(doc["n_cells"]))
        except InputFormatError:
            raise
        except (ClapError, ValueError, TypeError) as exc:
            raise InputFormatError(f"{source}: bad trace-cluster model: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> "TraceClusterModel":
        path = Path(path)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise ClapError(f"trace-cluster model {path} does not exist; "
                            "write one with clap navsim fit-traces") from None
        return cls.from_json(data, str(path))


def fit_trace_clusters(x, y, heading, settings: TraceClusterSettings = TraceClusterSettings()) -> TraceClusterModel:
    """Cluster frames by position and heading into road pieces of ~``settings.extent_m`` (module docstring).

    x, y: (N,) global metres; heading: (N,) radians. The same frames in any order give the same model; there is no
    random step, so no seed.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
    from sklearn.neighbors import radius_neighbors_graph

    x, y, heading = _frames_arrays(x, y, heading, "trace-cluster fit")
    if len(x) == 0:
        raise ClapError("trace-cluster fit: no frames to cluster")
    points = _features(x, y, heading, settings.heading_scale_m)
    points = points[np.lexsort(points.T[::-1])]  # a canonical frame order: the cell means below do not see the input's

    # 1. one point per occupied cell (np.unique sorts the cells, so their order is canonical too)
    _, cell_of = np.unique(np.floor(points / settings.cell_m).astype(np.int64), axis=0, return_inverse=True)
    cell_of = cell_of.reshape(-1)
    counts = np.bincount(cell_of)
    cells = np.zeros((len(counts), 4))
    np.add.at(cells, cell_of, points)
    cells /= counts[:, None]  # (M, 4)
    m = len(cells)

    # 2. spanning forest of the link graph; 3. its edges weighed by their length on the ground
    forest = minimum_spanning_tree(radius_neighbors_graph(cells, settings.link_radius_m, mode="distance")).tocoo()
    ground = np.hypot(*(cells[forest.row, :2] - cells[forest.col, :2]).T)
    ground = np.maximum(ground, 1e-6)  # a zero weight would read as no edge
    rows, cols = np.concatenate([forest.row, forest.col]), np.concatenate([forest.col, forest.row])
    tree = coo_matrix((np.concatenate([ground, ground]), (rows, cols)), shape=(m, m)).tocsr()  # symmetric
    n_roads, road_of = connected_components(tree, directed=False)
    order = np.argsort(road_of, kind="stable")  # each road's cells contiguous: cheap sub-trees
    tree = tree[order][:, order]
    bounds = np.searchsorted(road_of[order], np.arange(n_roads + 1))

    labels = np.empty(m, dtype=np.int64)
    n_clusters = 0
    for r in range(n_roads):
        lo, hi = int(bounds[r]), int(bounds[r + 1])
        nodes = order[lo:hi]
        if hi - lo == 1:
            labels[nodes] = n_clusters
            n_clusters += 1
            continue
        sub = tree[lo:hi, lo:hi]
        end = int(np.argmax(dijkstra(sub, directed=False, indices=0)))  # one end of the longest path
        along = dijkstra(sub, directed=False, indices=end)  # (cells,) metres along the road from that end
        length = float(along.max())
        n_bands = max(1, int(round(length / settings.extent_m)))
        band = np.minimum((along / (length / n_bands)).astype(np.int64), n_bands - 1)
        for b in range(n_bands):
            members = np.flatnonzero(band == b)
            if not len(members):
                continue
            n_parts, part = connected_components(sub[members][:, members], directed=False)
            labels[nodes[members]] = n_clusters + part
            n_clusters += n_parts
    centroids = np.zeros((n_clusters, 4))
    np.add.at(centroids, labels, cells)
    centroids /= np.bincount(labels, minlength=n_clusters)[:, None]
    return TraceClusterModel(settings, tuple(f"tc-{k:04d}" for k in range(n_clusters)), centroids, len(points), m)


class TraceClusterStrategy:
    """Roadblock = the trace cluster nearest to the frame's position and heading (a model from ``fit-traces``)."""

    name = "trace-cluster"

    def __init__(self, model_path: str | Path) -> None:
        self.path = Path(model_path)
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            raise ClapError(f"trace-cluster model {self.path} does not exist; "
                            "write one with clap navsim fit-traces") from None
        self.model = TraceClusterModel.from_json(data, str(self.path))
        # clap.hashing.file_digest of the same bytes, read once so the digest is the model's
        self._digest = hashlib.blake2b(data, digest_size=32).hexdigest()

    def assign(self, xy: np.ndarray, route_ids: list[list[str]], *,
               heading: np.ndarray | None = None) -> list[str | None]:
        if heading is None:
            raise ClapError("the trace-cluster strategy needs each frame's heading (assign(..., heading=...)): "
                            "clusters separate the two directions of a road")
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        heading = np.asarray(heading, dtype=np.float64).reshape(-1)
        if len(heading) != len(xy):
            raise ClapError(f"trace-cluster assignment: {len(xy)} positions but {len(heading)} headings")
        return self.model.assign(xy[:, 0], xy[:, 1], heading)

    def fingerprint(self) -> str:
        return f"{self.name}:{self._digest}"


def read_trace_frames(catalog: "Catalog", split: str):
    """The split's frames as a DataFrame with x, y, heading and the ingested roadblock_id."""
    import pyarrow.dataset as pads

    frames = catalog.read_table("frames", columns=["x", "y", "heading", "roadblock_id"],
                                filter=pads.field("split") == split).to_pandas()
    if frames.empty:
        raise ClapError(f"the catalog at {catalog.root} has no frames of split {split!r}; ingest it first "
                        f"(clap ingest --split {split} ...)")
    return frames


def adjusted_rand_against(model: TraceClusterModel, frames) -> float:
    """Adjusted Rand index of the trace clusters against ``frames.roadblock_id`` (the geofence's, when the catalog was
    ingested with it), over the frames that have one. A frame beyond every cluster's radius counts as one more
    label ("none"), so unassigned frames lower the score rather than leave it.

    frames: a DataFrame (or mapping of arrays) with x, y, heading and roadblock_id.
    """
    from sklearn.metrics import adjusted_rand_score

    truth = np.asarray(frames["roadblock_id"], dtype=object)
    keep = np.array([t is not None and t == t for t in truth], dtype=bool)  # t == t: not NaN
    if not keep.any():
        raise ClapError("no frame has a roadblock_id to compare the trace clusters with; ingest with a geofence")
    x, y, heading = (np.asarray(frames[c], dtype=np.float64)[keep] for c in ("x", "y", "heading"))
    found = ["none" if c is None else c for c in model.assign(x, y, heading)]
    return float(adjusted_rand_score(truth[keep].astype(str), found))
