"""Synthetic driving world: seeded voxel scenes, a KITTI camera, ray casting, depth errors.

Everything here is numpy/scipy. A scene is a SemanticKITTI-like label volume (x forward,
y left, z up; 51.2 m × 51.2 m × 6.4 m, minimum corner ``[0, -25.6, -2]`` m) filled with
boxes and ellipsoids of the 19 semantic classes, with class frequencies close to the
SemanticKITTI training profile. A camera at the sensor origin looks along +x; ``render``
casts one exact 3D-DDA ray per pixel through the grid; ``labels_with_unseen`` marks voxels no
camera ray reaches as 255; ``DepthErrorModel`` turns the true depth into the estimate of a
"frozen" depth network with heteroscedastic, spatially correlated error.

Conventions follow DESIGN.md "Camera and grid conventions": pixel (u, v) is column u, row v,
its ray is ``((u - cx)/fx, (v - cy)/fy, 1)`` in camera coordinates (x right, y down,
z forward), the camera depth is the ray parameter, and a grid-frame point p lies in voxel
``floor((p - origin) / voxel_size)``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

__all__ = [
    "CLASS_NAMES",
    "CLASS_COLORS",
    "SEMANTIC_KITTI_COUNTS",
    "SEMANTIC_KITTI_FREQUENCIES",
    "VOLUME_ORIGIN",
    "VOLUME_SIZE",
    "GROUND_TOP",
    "SceneObject",
    "Scene",
    "Camera",
    "kitti_camera",
    "DepthErrorModel",
    "Frame",
    "make_scene",
    "scene_stream",
    "render",
    "visible_voxels",
    "labels_with_unseen",
    "make_frame",
    "frame_stream",
    "class_frequencies",
]

CLASS_NAMES: tuple[str, ...] = (
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)  # fmt: skip
N_CLASSES = len(CLASS_NAMES)

# SemanticKITTI SSC training-set voxel counts per class (learning map 0..19).
SEMANTIC_KITTI_COUNTS = np.array([
    5.41773033e9, 1.57835390e7, 1.25136e5, 1.18809e5, 6.46799e5, 8.21951e5, 2.62978e5,
    2.83696e5, 2.0475e5, 6.16887030e7, 4.502961e6, 4.488365e7, 2.269923e6, 5.68402180e7,
    1.57196520e7, 1.58442623e8, 2.061623e6, 3.69705220e7, 1.151988e6, 3.34146e5,
])  # fmt: skip
SEMANTIC_KITTI_FREQUENCIES = SEMANTIC_KITTI_COUNTS / SEMANTIC_KITTI_COUNTS.sum()

VOLUME_ORIGIN = np.array([0.0, -25.6, -2.0])
VOLUME_SIZE = np.array([51.2, 51.2, 6.4])
# Nominal road-top height in the sensor frame: the camera (at the origin) sits about 1.75 m
# above the ground, as KITTI's does (1.65 m camera, 1.73 m LiDAR).
GROUND_TOP = -1.75

EMPTY, CAR, BICYCLE, MOTORCYCLE, TRUCK, OTHER_VEHICLE = 0, 1, 2, 3, 4, 5
PERSON, BICYCLIST, MOTORCYCLIST, ROAD, PARKING, SIDEWALK = 6, 7, 8, 9, 10, 11
OTHER_GROUND, BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN = 12, 13, 14, 15, 16, 17
POLE, TRAFFIC_SIGN = 18, 19

# RGB in [0, 1] per class, our own palette with hues like the usual SemanticKITTI colouring.
CLASS_COLORS = np.array([
    [0.00, 0.00, 0.00], [0.39, 0.59, 0.96], [0.39, 0.90, 0.96], [0.12, 0.24, 0.59],
    [0.31, 0.12, 0.71], [0.39, 0.31, 0.98], [1.00, 0.12, 0.12], [1.00, 0.16, 0.78],
    [0.59, 0.12, 0.35], [0.50, 0.45, 0.52], [1.00, 0.59, 1.00], [0.29, 0.00, 0.29],
    [0.69, 0.31, 0.31], [1.00, 0.78, 0.00], [1.00, 0.47, 0.20], [0.00, 0.69, 0.00],
    [0.53, 0.24, 0.00], [0.59, 0.94, 0.31], [1.00, 0.94, 0.59], [1.00, 0.00, 0.00],
], dtype=np.float32)  # fmt: skip
_SKY_TOP = np.array([0.55, 0.70, 0.90], dtype=np.float32)
_SKY_HORIZON = np.array([0.85, 0.88, 0.92], dtype=np.float32)

KITTI_SEQ08_FX = 707.0912
KITTI_SEQ08_CX = 601.8873
KITTI_SEQ08_CY = 183.1104
KITTI_WIDTH, KITTI_HEIGHT = 1241, 376

# Camera (x right, y down, z forward) -> grid (x forward, y left, z up): (x, y, z) -> (z, -x, -y).
_CAM_TO_GRID_ROTATION = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


# --------------------------------------------------------------------------- validation


def _check_voxel_size(voxel_size: float) -> tuple[float, tuple[int, int, int]]:
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, (int, float, np.floating)):
        raise TypeError(f"voxel_size: expected a number, got {type(voxel_size).__name__}")
    voxel_size = float(voxel_size)
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise ValueError(f"voxel_size: {voxel_size} is not a positive finite number")
    counts = VOLUME_SIZE / voxel_size
    rounded = np.rint(counts)
    if np.any(np.abs(counts - rounded) > 1e-6 * np.maximum(rounded, 1)) or np.any(rounded < 1):
        raise ValueError(
            f"voxel_size: {voxel_size} m does not divide the 51.2 m x 51.2 m x 6.4 m volume "
            "into whole voxels (use e.g. 0.2, 0.4 or 0.8)"
        )
    shape = tuple(int(n) for n in rounded)
    return voxel_size, (shape[0], shape[1], shape[2])


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: expected a non-negative integer, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed: {seed} is negative, expected a non-negative integer")
    return int(seed)


def _check_downscale(downscale: float) -> float:
    if isinstance(downscale, bool) or not isinstance(downscale, (int, float, np.floating)):
        raise TypeError(f"downscale: expected a number, got {type(downscale).__name__}")
    downscale = float(downscale)
    if not np.isfinite(downscale) or downscale <= 0:
        raise ValueError(f"downscale: {downscale} is not a positive finite number")
    width = int(round(KITTI_WIDTH / downscale))
    height = int(round(KITTI_HEIGHT / downscale))
    if width < 1 or height < 1:
        raise ValueError(f"downscale: {downscale} leaves an image of {height} x {width} pixels")
    return downscale


# --------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class SceneObject:
    """One placed object of a scene: its class, kind and the metric boxes it was built from.

    ``boxes`` holds ``(lo, hi)`` corner pairs in the grid frame (metres); ellipsoids are
    listed by their bounding box. ``moving`` marks traffic (SemanticKITTI folds moving
    objects into their static class, so it does not change the label).

    Examples
    --------
    >>> obj = SceneObject(1, "car", (((5.0, -2.0, -1.75), (9.0, 0.0, -0.3)),), moving=True)
    >>> CLASS_NAMES[obj.class_id], obj.moving
    ('car', True)
    """

    class_id: int
    kind: str
    boxes: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]
    moving: bool = False


@dataclass
class Scene:
    """A synthetic driving scene: the (X, Y, Z) uint8 label volume and what it was made of.

    Examples
    --------
    >>> scene = make_scene(0, voxel_size=0.8)
    >>> scene.grid_shape, scene.labels.dtype.name, scene.origin.tolist()
    ((64, 64, 8), 'uint8', [0.0, -25.6, -2.0])
    """

    labels: np.ndarray
    voxel_size: float
    origin: np.ndarray
    grid_shape: tuple[int, int, int]
    objects: list[SceneObject] = field(default_factory=list)
    seed: int = 0

    def voxel_centers(self, axis: int) -> np.ndarray:
        """Centre coordinates (metres) of the voxels along one grid axis.

        Examples
        --------
        >>> make_scene(0, voxel_size=0.8).voxel_centers(2)[:2].round(2).tolist()
        [-1.6, -0.8]
        """
        return self.origin[axis] + (np.arange(self.grid_shape[axis]) + 0.5) * self.voxel_size


class _Painter:
    """Rasterizes metric boxes and ellipsoids into a label volume by slicing."""

    def __init__(self, labels: np.ndarray, voxel_size: float) -> None:
        self.labels = labels
        self.voxel_size = voxel_size
        self.origin = VOLUME_ORIGIN
        self.shape = labels.shape

    def _span(self, lo: float, hi: float, axis: int, inset: int = 0) -> slice | None:
        # A voxel belongs to the box when its centre does; a box thinner than a voxel still
        # gets the voxel holding its middle, so thin objects survive on coarse grids. The
        # inset (for hollowing) is applied before clipping to the volume, so a box running
        # out of the volume stays open there.
        scaled_lo = (lo - self.origin[axis]) / self.voxel_size
        scaled_hi = (hi - self.origin[axis]) / self.voxel_size
        start = int(np.floor(scaled_lo + 0.5))
        stop = int(np.floor(scaled_hi + 0.5))
        if stop <= start:
            start = int(np.floor(0.5 * (scaled_lo + scaled_hi)))
            stop = start + 1
        start, stop = max(start + inset, 0), min(stop - inset, self.shape[axis])
        return slice(start, stop) if stop > start else None

    def spans(self, lo, hi, insets=(0, 0, 0)) -> tuple[slice, slice, slice] | None:
        out = tuple(self._span(lo[a], hi[a], a, insets[a]) for a in range(3))
        return None if any(s is None for s in out) else out  # type: ignore[return-value]

    def box(self, lo, hi, class_id: int, shell: bool = False, only_empty: bool = False) -> None:
        spans = self.spans(lo, hi)
        if spans is None:
            return
        if only_empty:
            view = self.labels[spans]
            view[view == EMPTY] = class_id
        else:
            self.labels[spans] = class_id
        if shell:
            self.clear_interior(lo, hi)

    def clear_interior(self, lo, hi, open_bottom: bool = False) -> None:
        # Hollow objects: SemanticKITTI labels come from accumulated LiDAR surfaces, so large
        # objects are shells (and a vehicle's underside is never scanned).
        bottom = self._span(lo[2], hi[2], 2)
        inner = self.spans(lo, hi, insets=(1, 1, 1))
        if inner is None or bottom is None:
            return
        if open_bottom:
            inner = (inner[0], inner[1], slice(bottom.start, inner[2].stop))
        self.labels[inner] = EMPTY

    def ellipsoid(self, center, radii, class_id: int, only_empty: bool = False) -> None:
        center = np.asarray(center, dtype=float)
        radii = np.asarray(radii, dtype=float)
        spans = self.spans(center - radii, center + radii)
        if spans is None:
            return
        axes = [
            self.origin[a] + (np.arange(spans[a].start, spans[a].stop) + 0.5) * self.voxel_size
            for a in range(3)
        ]
        dist = (
            ((axes[0] - center[0]) / radii[0])[:, None, None] ** 2
            + ((axes[1] - center[1]) / radii[1])[None, :, None] ** 2
            + ((axes[2] - center[2]) / radii[2])[None, None, :] ** 2
        )
        inside = dist <= 1.0
        if not inside.any():
            inside = dist == dist.min()
        view = self.labels[spans]
        if only_empty:
            inside &= view == EMPTY
        view[inside] = class_id


class _Layout:
    """Remembers object footprints (x0, x1, y0, y1) so new objects avoid old ones."""

    def __init__(self) -> None:
        self.footprints: list[tuple[float, float, float, float]] = []

    def is_free(self, x0: float, x1: float, y0: float, y1: float, margin: float = 0.3) -> bool:
        for a0, a1, b0, b1 in self.footprints:
            if x0 < a1 + margin and a0 < x1 + margin and y0 < b1 + margin and b0 < y1 + margin:
                return False
        return True

    def add(self, x0: float, x1: float, y0: float, y1: float) -> None:
        self.footprints.append((x0, x1, y0, y1))


def _count(rng: np.random.Generator, probabilities: list[float]) -> int:
    """Draws how many objects of a kind a scene gets: P(k) = probabilities[k]."""
    p = np.asarray(probabilities, dtype=float)
    return int(rng.choice(p.size, p=p / p.sum()))


def make_scene(seed: int, voxel_size: float = 0.2) -> Scene:
    """Generates a seeded procedural driving scene in the SemanticKITTI volume.

    The road runs along x (sometimes with a crossing street), flanked by parking strips,
    sidewalks, terrain, fences, vegetation, poles with traffic signs and buildings; vehicles,
    persons and riders stand on the road and sidewalks. Objects are generated in metres and
    rasterized directly at ``voxel_size`` (0.2 m gives 256 x 256 x 32, 0.4 m 128 x 128 x 16,
    0.8 m 64 x 64 x 8): a voxel takes a box's class when its centre lies in the box, and a box
    thinner than a voxel keeps the voxel holding its middle.

    Parameters
    ----------
    seed : int
        Non-negative seed; the same seed and voxel size give the same scene.
    voxel_size : float
        Edge length in metres; must divide 51.2 m and 6.4 m into whole voxels.

    Returns
    -------
    Scene

    Examples
    --------
    >>> scene = make_scene(3, voxel_size=0.4)
    >>> scene.labels.shape
    (128, 128, 16)
    >>> bool((scene.labels == make_scene(3, voxel_size=0.4).labels).all())
    True
    """
    seed = _check_seed(seed)
    voxel_size, shape = _check_voxel_size(voxel_size)
    rng = np.random.default_rng(seed)
    labels = np.zeros(shape, dtype=np.uint8)
    paint = _Painter(labels, voxel_size)
    layout = _Layout()
    objects: list[SceneObject] = []
    g = GROUND_TOP
    floor = VOLUME_ORIGIN[2]
    x_max = VOLUME_ORIGIN[0] + VOLUME_SIZE[0]
    y_min, y_max = VOLUME_ORIGIN[1], VOLUME_ORIGIN[1] + VOLUME_SIZE[1]

    def record(class_id: int, kind: str, boxes, moving: bool = False) -> None:
        boxes = tuple((tuple(map(float, lo)), tuple(map(float, hi))) for lo, hi in boxes)
        objects.append(SceneObject(class_id, kind, boxes, moving))

    # ---- ground: terrain everywhere, then the road, parking, sidewalks, other-ground
    paint.box((-1, y_min - 1, floor), (x_max + 1, y_max + 1, g), TERRAIN)
    road_width = rng.uniform(10.0, 17.0)
    road_center = rng.uniform(-2.0, 2.0)
    road_lo, road_hi = road_center - road_width / 2, road_center + road_width / 2
    paint.box((-1, road_lo, floor), (x_max + 1, road_hi, g), ROAD)
    record(ROAD, "road", [((0, road_lo, floor), (x_max, road_hi, g))])

    crossing: tuple[float, float] | None = None
    if rng.random() < 0.45:
        c0 = rng.uniform(14.0, 38.0)
        crossing = (c0, c0 + rng.uniform(7.0, 11.0))
    # Side s = +1 is the left (y > 0), s = -1 the right.
    side_info: dict[int, dict[str, float]] = {}
    for s in (1, -1):
        edge = road_hi if s > 0 else road_lo
        info: dict[str, float] = {"edge": edge}
        if rng.random() < 0.55:
            px0 = rng.uniform(0.0, 25.0)
            px1 = min(px0 + rng.uniform(12.0, 35.0), x_max)
            inner = edge - s * 2.5
            lo_y, hi_y = sorted((inner, edge))
            paint.box((px0, lo_y, floor), (px1, hi_y, g), PARKING)
            record(PARKING, "parking", [((px0, lo_y, floor), (px1, hi_y, g))])
            info.update(parking_x0=px0, parking_x1=px1, parking_inner=inner)
        sw_width = rng.uniform(4.5, 8.0) if rng.random() < 0.92 else 0.0
        sw_outer = edge + s * sw_width
        if sw_width > 0:
            lo_y, hi_y = sorted((edge, sw_outer))
            paint.box((-1, lo_y, floor), (x_max + 1, hi_y, g), SIDEWALK)
            record(SIDEWALK, "sidewalk", [((0, lo_y, floor), (x_max, hi_y, g))])
        info["sidewalk_outer"] = sw_outer
        info["sidewalk_width"] = sw_width
        info["building_front"] = sw_outer + s * rng.uniform(1.0, 8.0)
        side_info[s] = info
    if crossing is not None:
        paint.box((crossing[0], y_min - 1, floor), (crossing[1], y_max + 1, g), ROAD)
        record(ROAD, "crossing", [((crossing[0], y_min, floor), (crossing[1], y_max, g))])
        # Static structures keep clear of the crossing street.
        layout.add(crossing[0], crossing[1], y_min - 5, road_lo - 0.01)
        layout.add(crossing[0], crossing[1], road_hi + 0.01, y_max + 5)
    # The ego vehicle's own footprint stays clear.
    layout.add(-5.0, 3.0, -1.5, 1.5)

    for _ in range(_count(rng, [0.15, 0.35, 0.3, 0.2])):
        for _attempt in range(10):
            s = 1 if rng.random() < 0.5 else -1
            info = side_info[s]
            near = info["sidewalk_outer"] + s * 0.3
            far = info["building_front"]
            if abs(far - near) < 1.5:
                continue
            length, width = rng.uniform(4.0, 12.0), min(rng.uniform(2.5, 6.0), abs(far - near))
            x0 = rng.uniform(0.0, x_max - length)
            y0 = near if s > 0 else near - width
            if layout.is_free(x0, x0 + length, y0, y0 + width, margin=0.0):
                paint.box((x0, y0, floor), (x0 + length, y0 + width, g), OTHER_GROUND)
                record(OTHER_GROUND, "plaza", [((x0, y0, floor), (x0 + length, y0 + width, g))])
                break

    # ---- buildings: shells behind the terrain strip, running out of the volume sideways
    for s in (1, -1):
        if rng.random() > 0.75:
            continue
        front = side_info[s]["building_front"]
        x = rng.uniform(-6.0, 6.0)
        while x < x_max:
            length = rng.uniform(8.0, 26.0)
            depth = rng.uniform(8.0, 16.0)
            height = rng.uniform(4.0, 14.0)
            setback = rng.uniform(0.0, 3.0)
            y_front = front + s * setback
            lo_y, hi_y = sorted((y_front, y_front + s * depth))
            x1 = min(x + length, x_max + 8.0)
            if rng.random() < 0.85 and layout.is_free(x, x1, lo_y, hi_y, margin=0.0):
                lo, hi = (x, lo_y, floor), (x1, hi_y, g + height)
                paint.box(lo, hi, BUILDING, shell=True)
                layout.add(x, x1, lo_y, hi_y)
                record(BUILDING, "building", [(lo, hi)])
            x = x1 + rng.uniform(1.0, 10.0)

    # ---- fences along the sidewalks' outer edges
    for s in (1, -1):
        for _ in range(_count(rng, [0.05, 0.2, 0.35, 0.4])):
            y_line = side_info[s]["sidewalk_outer"] + s * rng.uniform(0.1, 1.0)
            thickness = rng.uniform(0.25, 0.5)
            length = rng.uniform(12.0, 45.0)
            x0 = rng.uniform(-2.0, x_max - 4.0)
            x1 = min(x0 + length, x_max + 1.0)
            lo_y, hi_y = sorted((y_line, y_line + s * thickness))
            if layout.is_free(x0, x1, lo_y, hi_y, margin=0.1):
                lo, hi = (x0, lo_y, g), (x1, hi_y, g + rng.uniform(1.2, 2.6))
                paint.box(lo, hi, FENCE)
                layout.add(x0, x1, lo_y, hi_y)
                record(FENCE, "fence", [(lo, hi)])

    # ---- vegetation: trees (trunk + canopy), hedges and bushes in the terrain strips
    def terrain_y(s: int, rng_margin: float = 0.5) -> float:
        a = side_info[s]["sidewalk_outer"] + s * rng_margin
        b = side_info[s]["building_front"] + s * 6.0
        return float(rng.uniform(min(a, b), max(a, b)))

    for _ in range(int(rng.integers(5, 14))):
        for _attempt in range(8):
            s = 1 if rng.random() < 0.5 else -1
            x_c, y_c = rng.uniform(2.0, x_max + 2.0), terrain_y(s)
            half = rng.uniform(0.15, 0.3)
            if not layout.is_free(x_c - half, x_c + half, y_c - half, y_c + half, margin=0.5):
                continue
            radius = rng.uniform(1.6, 3.2)
            radius_z = rng.uniform(1.2, 2.2)
            canopy_z = g + rng.uniform(3.4, 5.5)
            trunk_top = canopy_z - 0.5 * radius_z
            paint.ellipsoid((x_c, y_c, canopy_z), (radius, radius, radius_z), VEGETATION)
            lo, hi = (x_c - half, y_c - half, g), (x_c + half, y_c + half, trunk_top)
            paint.box(lo, hi, TRUNK)
            layout.add(x_c - half, x_c + half, y_c - half, y_c + half)
            canopy_lo = (x_c - radius, y_c - radius, canopy_z - radius_z)
            canopy_hi = (x_c + radius, y_c + radius, canopy_z + radius_z)
            record(VEGETATION, "canopy", [(canopy_lo, canopy_hi)])
            record(TRUNK, "trunk", [(lo, hi)])
            break
    for s in (1, -1, 1, -1):
        if rng.random() < 0.6:
            y_line = side_info[s]["sidewalk_outer"] + s * rng.uniform(0.2, 2.0)
            thickness = rng.uniform(1.0, 2.5)
            x0 = rng.uniform(-2.0, x_max - 5.0)
            x1 = min(x0 + rng.uniform(8.0, 35.0), x_max + 1.0)
            lo_y, hi_y = sorted((y_line, y_line + s * thickness))
            if layout.is_free(x0, x1, lo_y, hi_y, margin=0.0):
                lo, hi = (x0, lo_y, floor), (x1, hi_y, g + rng.uniform(0.8, 2.4))
                paint.box(lo, hi, VEGETATION)
                layout.add(x0, x1, lo_y, hi_y)
                record(VEGETATION, "hedge", [(lo, hi)])
    for _ in range(int(rng.integers(4, 12))):
        s = 1 if rng.random() < 0.5 else -1
        x_c, y_c = rng.uniform(0.0, x_max), terrain_y(s)
        radii = np.array([rng.uniform(0.6, 1.6), rng.uniform(0.6, 1.6), rng.uniform(0.5, 1.1)])
        if layout.is_free(x_c - radii[0], x_c + radii[0], y_c - radii[1], y_c + radii[1]):
            center = (x_c, y_c, g + 0.6 * radii[2])
            paint.ellipsoid(center, radii, VEGETATION, only_empty=True)
            layout.add(x_c - radii[0], x_c + radii[0], y_c - radii[1], y_c + radii[1])
            record(VEGETATION, "bush", [(np.subtract(center, radii), np.add(center, radii))])

    # ---- poles (street lights, sign posts) near the kerb, some carrying a traffic sign
    for _ in range(int(rng.integers(3, 8))):
        for _attempt in range(8):
            s = 1 if rng.random() < 0.5 else -1
            info = side_info[s]
            y_c = info["edge"] + s * rng.uniform(0.3, max(0.4, info["sidewalk_width"] - 0.2))
            x_c = rng.uniform(3.0, x_max)
            half = rng.uniform(0.12, 0.22)
            if not layout.is_free(x_c - half, x_c + half, y_c - half, y_c + half, margin=0.4):
                continue
            height = rng.uniform(3.5, 8.0)
            lo, hi = (x_c - half, y_c - half, g), (x_c + half, y_c + half, g + height)
            paint.box(lo, hi, POLE)
            layout.add(x_c - half, x_c + half, y_c - half, y_c + half)
            record(POLE, "pole", [(lo, hi)])
            if rng.random() < 0.8:
                # The plate faces oncoming traffic: thin along x, wide along y.
                plate_z = g + min(height - 0.3, rng.uniform(2.0, 3.2))
                w, h = rng.uniform(0.8, 1.4), rng.uniform(0.6, 1.2)
                lo = (x_c - half - 0.25, y_c - w / 2, plate_z - h / 2)
                hi = (x_c - half, y_c + w / 2, plate_z + h / 2)
                paint.box(lo, hi, TRAFFIC_SIGN)
                record(TRAFFIC_SIGN, "sign", [(lo, hi)])
            break

    # ---- vehicles (hollow boxes with a cabin), parked at the kerb/parking or driving
    lanes = _lane_centers(road_lo, road_hi)

    def place_vehicle(class_id: int, length: float, width: float, height: float,
                      moving: bool, tries: int = 12) -> bool:  # fmt: skip
        for _attempt in range(tries):
            along_y = crossing is not None and moving and rng.random() < 0.3
            if along_y:
                y_c = rng.uniform(y_min + 3.0, y_max - 3.0)
                x_c = rng.uniform(crossing[0] + width / 2 + 0.3, crossing[1] - width / 2 - 0.3)
            elif moving:
                y_c = lanes[int(rng.integers(len(lanes)))] + rng.normal(0.0, 0.2)
                x_c = rng.uniform(6.0 + length / 2, x_max + 1.0)
            else:
                s = 1 if rng.random() < 0.5 else -1
                info = side_info[s]
                if "parking_inner" in info and rng.random() < 0.7:
                    y_c = 0.5 * (info["parking_inner"] + info["edge"])
                    x_c = rng.uniform(info["parking_x0"], info["parking_x1"])
                else:
                    y_c = info["edge"] - s * (width / 2 + rng.uniform(0.1, 0.4))
                    x_c = rng.uniform(-1.0, x_max + 1.0)
            half_x, half_y = (width / 2, length / 2) if along_y else (length / 2, width / 2)
            x0, x1, y0, y1 = x_c - half_x, x_c + half_x, y_c - half_y, y_c + half_y
            if not layout.is_free(x0, x1, y0, y1, margin=0.4):
                continue
            layout.add(x0, x1, y0, y1)
            boxes = _vehicle_boxes(class_id, (x0, x1, y0, y1), along_y, height, rng)
            for lo, hi in boxes:
                paint.box(lo, hi, class_id)
            for lo, hi in boxes:
                paint.clear_interior(lo, hi, open_bottom=lo[2] <= g)
            kind = {CAR: "car", TRUCK: "truck", OTHER_VEHICLE: "van"}[class_id]
            record(class_id, kind, boxes, moving)
            return True
        return False

    for _ in range(int(rng.integers(3, 11))):
        place_vehicle(CAR, rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.65),
                      moving=False)  # fmt: skip
    for _ in range(int(rng.integers(0, 4))):
        place_vehicle(CAR, rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.65),
                      moving=True)  # fmt: skip
    for _ in range(_count(rng, [0.72, 0.24, 0.04])):
        place_vehicle(TRUCK, rng.uniform(4.5, 6.5), rng.uniform(2.1, 2.5), rng.uniform(2.2, 2.9),
                      moving=rng.random() < 0.5)  # fmt: skip
    for _ in range(_count(rng, [0.45, 0.4, 0.15])):
        # Mostly trailers and caravans, sometimes a van or minibus.
        if rng.random() < 0.8:
            size = rng.uniform(2.5, 4.0), rng.uniform(1.6, 2.0), rng.uniform(1.3, 2.0)
        else:
            size = rng.uniform(4.5, 5.8), rng.uniform(1.9, 2.1), rng.uniform(2.1, 2.5)
        place_vehicle(OTHER_VEHICLE, *size, moving=rng.random() < 0.5)

    # ---- two-wheelers and people: small solid boxes
    def place_small(class_id: int, kind: str, parts, where: str, tries: int = 20) -> bool:
        length = max(hi[0] for _, hi in parts)
        width = max(hi[1] for _, hi in parts)
        for _attempt in range(tries):
            s = 1 if rng.random() < 0.5 else -1
            info = side_info[s]
            if where == "sidewalk":
                if info["sidewalk_width"] <= 0.8:
                    continue
                y_c = info["edge"] + s * rng.uniform(0.4, info["sidewalk_width"] - 0.4)
                x_c = rng.uniform(3.0, x_max - 1.0)
            elif where == "kerb":
                y_c = info["edge"] - s * rng.uniform(0.5, 1.2)
                x_c = rng.uniform(5.0, x_max - 1.0)
            elif where == "crossing" and crossing is not None:
                y_c = rng.uniform(road_lo, road_hi)
                x_c = rng.uniform(crossing[0], crossing[1])
            else:  # a lane
                y_c = lanes[int(rng.integers(len(lanes)))] + rng.normal(0.0, 0.3)
                x_c = rng.uniform(7.0, x_max - 1.0)
            x0, y0 = x_c - length / 2, y_c - width / 2
            if not layout.is_free(x0, x0 + length, y0, y0 + width, margin=0.3):
                continue
            layout.add(x0, x0 + length, y0, y0 + width)
            boxes = [((x0 + lo[0], y0 + lo[1], g + lo[2]), (x0 + hi[0], y0 + hi[1], g + hi[2]))
                     for lo, hi in parts]  # fmt: skip
            for lo, hi in boxes:
                paint.box(lo, hi, class_id)
            record(class_id, kind, boxes, moving=where in ("kerb", "lane", "crossing"))
            return True
        return False

    for _ in range(_count(rng, [0.08, 0.34, 0.32, 0.17, 0.09])):
        w = rng.uniform(0.45, 0.6)
        where = "crossing" if crossing is not None and rng.random() < 0.3 else "sidewalk"
        place_small(PERSON, "person", [((0, 0, 0), (w, w, rng.uniform(1.55, 1.9)))], where)
    for _ in range(_count(rng, [0.1, 0.62, 0.28])):
        rider = rng.uniform(1.65, 1.85)
        parts = [((0, 0, 0), (1.7, 0.4, 1.0)), ((0.55, 0, 1.0), (1.15, 0.4, rider))]
        place_small(BICYCLIST, "bicyclist", parts, "kerb" if rng.random() < 0.7 else "lane")
    for _ in range(_count(rng, [0.6, 0.33, 0.07])):
        parts = [((0, 0, 0), (2.0, 0.7, 1.0)), ((0.6, 0.05, 1.0), (1.3, 0.65, 1.6))]
        place_small(MOTORCYCLIST, "motorcyclist", parts, "lane" if rng.random() < 0.6 else "kerb")
    for _ in range(_count(rng, [0.4, 0.35, 0.15, 0.1])):
        place_small(BICYCLE, "bicycle", [((0, 0, 0), (1.7, 0.3, 1.0))], "sidewalk")
    for _ in range(_count(rng, [0.7, 0.25, 0.05])):
        place_small(MOTORCYCLE, "motorcycle", [((0, 0, 0), (1.9, 0.65, 1.1))], "sidewalk")

    return Scene(labels, voxel_size, VOLUME_ORIGIN.copy(), shape, objects, seed)


def _lane_centers(road_lo: float, road_hi: float) -> list[float]:
    """Centres of the ~3.5 m driving lanes across a road (at least one)."""
    n_lanes = max(1, int((road_hi - road_lo) // 3.5))
    width = (road_hi - road_lo) / n_lanes
    return [road_lo + (i + 0.5) * width for i in range(n_lanes)]


def _vehicle_boxes(class_id: int, footprint, along_y: bool, height: float,
                   rng: np.random.Generator) -> list:  # fmt: skip
    """A vehicle as a lower body plus a cabin (car), cab plus cargo box (truck) or one box (van)."""
    x0, x1, y0, y1 = footprint
    g = GROUND_TOP
    length_axis = 1 if along_y else 0
    lo_all, hi_all = np.array([x0, y0, g]), np.array([x1, y1, g + height])
    length = hi_all[length_axis] - lo_all[length_axis]
    # Facing: the cabin/cab sits towards the front, which is +length or -length at random.
    forward = 1.0 if rng.random() < 0.5 else -1.0

    def sub(a: float, b: float, z0: float, z1: float, inset: float = 0.0):
        lo, hi = lo_all.copy(), hi_all.copy()
        start = lo_all[length_axis] if forward > 0 else hi_all[length_axis]
        p, q = sorted((start + forward * a * length, start + forward * b * length))
        lo[length_axis], hi[length_axis] = p, q
        across = 1 - length_axis
        lo[across] += inset
        hi[across] -= inset
        lo[2], hi[2] = g + z0, g + z1
        return (tuple(lo), tuple(hi))

    if class_id == CAR:
        body_top = 0.58 * height
        return [sub(0.0, 1.0, 0.0, body_top), sub(0.22, 0.78, body_top, height, inset=0.12)]
    if class_id == TRUCK:
        cab = 2.2 / length
        return [sub(1.0 - cab, 1.0, 0.0, 0.85 * height), sub(0.0, 1.0 - cab - 0.05, 0.0, height)]
    return [sub(0.0, 1.0, 0.0, height)]


def scene_stream(n_scenes: int, seed: int, voxel_size: float = 0.2) -> Iterator[Scene]:
    """Yields ``n_scenes`` independent scenes whose seeds derive from one seed.

    Examples
    --------
    >>> [s.grid_shape for s in scene_stream(2, seed=7, voxel_size=0.8)]
    [(64, 64, 8), (64, 64, 8)]
    """
    for scene_seed in _derived_seeds(n_scenes, seed):
        yield make_scene(scene_seed, voxel_size=voxel_size)


def _derived_seeds(n: int, seed: int) -> list[int]:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"n_scenes: expected an integer, got {type(n).__name__}")
    if n < 0:
        raise ValueError(f"n_scenes: {n} is negative")
    seed = _check_seed(seed)
    state = np.random.SeedSequence(seed).generate_state(max(int(n), 1), dtype=np.uint32)
    return [int(s) for s in state[: int(n)]]


def class_frequencies(labels: np.ndarray, n_classes: int = N_CLASSES) -> np.ndarray:
    """Fraction of voxels per class over a label volume or a stack of them (255 not counted).

    Examples
    --------
    >>> class_frequencies(np.array([0, 0, 1, 255], dtype=np.uint8), n_classes=2).tolist()
    [0.6666666666666666, 0.3333333333333333]
    """
    flat = np.asarray(labels).ravel()
    flat = flat[flat != 255]
    counts = np.bincount(flat, minlength=n_classes)[:n_classes].astype(float)
    return counts / max(counts.sum(), 1.0)


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics in pixels, image size and the 4x4 camera-to-grid pose.

    Examples
    --------
    >>> cam = kitti_camera(downscale=4)
    >>> (cam.width, cam.height), round(cam.fx, 4)
    ((310, 94), 176.7728)
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    cam_to_grid: np.ndarray
    downscale: float = 1.0

    @property
    def intrinsics(self) -> np.ndarray:
        """The 3x3 matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Camera-frame ray directions ``((u - cx)/fx, (v - cy)/fy, 1)`` for pixel coordinates.

        Examples
        --------
        >>> kitti_camera().rays(np.array([601.8873]), np.array([183.1104])).round(6).tolist()
        [[0.0, 0.0, 1.0]]
        """
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)

    def pixel_rays(self) -> np.ndarray:
        """Ray directions of every pixel, shape (H, W, 3)."""
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        return self.rays(u, v)


def kitti_camera(downscale: float = 1.0) -> Camera:
    """The KITTI sequence-08 left colour camera at the sensor origin, looking along +x.

    Intrinsics f = 707.0912, c = (601.8873, 183.1104), image 1241 x 376, all divided by
    ``downscale`` (image size rounded). The camera frame (x right, y down, z forward) maps to
    the grid frame as (x, y, z) -> (z, -x, -y) with no translation, so the road top
    (``GROUND_TOP``) is 1.75 m below the camera.

    Examples
    --------
    >>> kitti_camera().cam_to_grid[:3, :3] @ np.array([1.0, 2.0, 3.0])
    array([ 3., -1., -2.])
    """
    downscale = _check_downscale(downscale)
    pose = np.eye(4)
    pose[:3, :3] = _CAM_TO_GRID_ROTATION
    return Camera(
        fx=KITTI_SEQ08_FX / downscale,
        fy=KITTI_SEQ08_FX / downscale,
        cx=KITTI_SEQ08_CX / downscale,
        cy=KITTI_SEQ08_CY / downscale,
        width=int(round(KITTI_WIDTH / downscale)),
        height=int(round(KITTI_HEIGHT / downscale)),
        cam_to_grid=pose,
        downscale=downscale,
    )


# --------------------------------------------------------------------------- ray casting


def _clearance(labels: np.ndarray) -> np.ndarray:
    """Chessboard distance (voxels) from each voxel to the nearest occupied one, flattened."""
    empty = labels == EMPTY
    if empty.all():
        return np.full(labels.size, max(labels.shape) + 1, dtype=np.int64)
    return ndimage.distance_transform_cdt(empty, metric="chessboard").astype(np.int64).ravel()


def _cast(scene: Scene, camera: Camera, directions: np.ndarray, seen: np.ndarray | None = None):
    """Exact 3D-DDA of camera rays (N, 3) through the label volume, all rays in lockstep.

    Returns per ray the camera depth of the first occupied voxel's entry point (inf if none),
    its class (0 if none), the axis of the entry face (0, 1, 2; 3 if the ray starts inside
    it) and its flat voxel index (-1 if none). Marks every traversed voxel in ``seen``.
    """
    labels_flat = scene.labels.ravel()
    shape = np.array(scene.grid_shape)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    vs = scene.voxel_size
    rotation, eye = camera.cam_to_grid[:3, :3], camera.cam_to_grid[:3, 3]
    # With camera rays of unit z, the ray parameter t is the camera depth.
    d = directions @ rotation.T
    n = d.shape[0]
    lo, hi = scene.origin, scene.origin + shape * vs
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a, t_b = (lo - eye) / d, (hi - eye) / d
    parallel = d == 0
    inside_slab = (eye >= lo) & (eye <= hi)
    t_a = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), t_a)
    t_b = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), t_b)
    t_near_axis = np.minimum(t_a, t_b)
    t_near = t_near_axis.max(axis=1)
    t_far = np.maximum(t_a, t_b).min(axis=1)
    t_start = np.maximum(t_near, 0.0)

    depth = np.full(n, np.inf)
    semantic = np.zeros(n, dtype=np.uint8)
    face = np.full(n, 3, dtype=np.int8)
    hit_index = np.full(n, -1, dtype=np.int64)

    ray = np.nonzero(t_start < t_far)[0]
    t = t_start[ray]
    d = d[ray]
    step = np.where(d > 0, 1, -1)
    upper = (step > 0).astype(np.int64)
    idx = np.floor((eye + t[:, None] * d - lo) / vs).astype(np.int64)
    axis_now = np.where(t_near[ray] >= 0, np.argmax(t_near_axis[ray], axis=1), 3).astype(np.int8)
    # The entry axis index is set exactly; the others clip away round-off at the boundary.
    for a in range(3):
        on_axis = axis_now == a
        idx[on_axis, a] = np.where(step[on_axis, a] > 0, 0, shape[a] - 1)
    idx = np.clip(idx, 0, shape - 1)

    def crossings(index: np.ndarray, rows: np.ndarray | slice) -> np.ndarray:
        # Ray parameter of the next boundary plane on each axis, straight from the indices.
        with np.errstate(divide="ignore", invalid="ignore"):
            out = (lo + (index + upper[rows]) * vs - eye) / d[rows]
        out[~np.isfinite(out)] = np.inf
        return out

    t_next = crossings(idx, slice(None))
    with np.errstate(divide="ignore"):
        period = vs / np.abs(d)
    tx, ty, tz = (np.ascontiguousarray(t_next[:, a]) for a in range(3))
    px, py, pz = (np.ascontiguousarray(period[:, a]) for a in range(3))
    sx, sy, sz = (step[:, a] * strides[a] for a in range(3))
    flat = idx @ strides
    t_exit = t_far[ray] - 1e-9 * np.maximum(1.0, np.abs(t_far[ray]))
    # Empty-space leaping, used when voxels need not be marked: from a voxel at chessboard
    # distance D >= 2 from every occupied voxel, all voxels within D - 1 in each axis are
    # empty, so the ray may jump that far; the first hit is still entered by an exact DDA
    # step, since only a voxel adjacent to an occupied one can step into it.
    clearance = _clearance(scene.labels) if seen is None else None
    reach = vs / np.abs(d).max(axis=1)

    while ray.size:
        if seen is not None:
            seen[flat] = True
        lab = labels_flat[flat]
        hit = lab != EMPTY
        if hit.any():
            hr = ray[hit]
            depth[hr] = t[hit]
            semantic[hr] = lab[hit]
            face[hr] = axis_now[hit]
            hit_index[hr] = flat[hit]
        step_x = (tx <= ty) & (tx <= tz)
        step_y = ~step_x & (ty <= tz)
        step_z = ~(step_x | step_y)
        new_t = np.minimum(np.minimum(tx, ty), tz)
        new_flat = flat + np.where(step_x, sx, np.where(step_y, sy, sz))
        tx = np.where(step_x, tx + px, tx)
        ty = np.where(step_y, ty + py, ty)
        tz = np.where(step_z, tz + pz, tz)
        axis_now = np.where(step_x, 0, np.where(step_y, 1, 2)).astype(np.int8)
        if clearance is not None:
            room = clearance[flat] - 1
            jumpers = np.nonzero(room >= 1)[0]
            if jumpers.size:
                f = flat[jumpers]
                old = np.stack([f // strides[0], (f // strides[1]) % shape[1], f % shape[2]], 1)
                r = room[jumpers][:, None]
                t_jump = t[jumpers] + room[jumpers] * reach[jumpers]
                point = eye + t_jump[:, None] * d[jumpers]
                landed = np.floor((point - lo) / vs).astype(np.int64)
                landed = np.clip(np.clip(landed, old - r, old + r), 0, shape - 1)
                cross = crossings(landed, jumpers)
                new_t[jumpers] = t_jump
                new_flat[jumpers] = landed @ strides
                tx[jumpers], ty[jumpers], tz[jumpers] = cross[:, 0], cross[:, 1], cross[:, 2]
        keep = ~hit & (new_t < t_exit)
        t, flat = new_t, new_flat
        if not keep.all():
            ray, t, flat, t_exit, reach = ray[keep], t[keep], flat[keep], t_exit[keep], reach[keep]
            tx, ty, tz, px, py, pz = tx[keep], ty[keep], tz[keep], px[keep], py[keep], pz[keep]
            sx, sy, sz, axis_now = sx[keep], sy[keep], sz[keep], axis_now[keep]
            d, upper = d[keep], upper[keep]
    return depth, semantic, face, hit_index


def _check_scene_camera(scene: Scene, camera: Camera) -> None:
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a Scene, got {type(scene).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")


def render(scene: Scene, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-casts a scene into a shaded class-coloured image, camera z-depth and class map.

    Each pixel's ray is traced exactly (3D-DDA) to the first occupied voxel it enters; the
    depth is the camera z of that entry point, the class that voxel's label. Rays that leave
    the grid get depth ``inf`` and class 0 and show a sky gradient. Colour = class colour x
    face shading (top faces brightest, sides darker) x per-voxel texture, fading with
    distance, plus mild pixel noise (seeded by the scene seed).

    Returns
    -------
    image : (3, H, W) float32 in [0, 1]
    depth : (H, W) float32, inf where the ray leaves the grid
    semantic : (H, W) uint8

    Examples
    --------
    >>> scene, cam = make_scene(1, voxel_size=0.8), kitti_camera(downscale=16)
    >>> image, depth, semantic = render(scene, cam)
    >>> image.shape, depth.shape, semantic.dtype.name
    ((3, 24, 78), (24, 78), 'uint8')
    """
    _check_scene_camera(scene, camera)
    h, w = camera.height, camera.width
    directions = camera.pixel_rays().reshape(-1, 3)
    depth, semantic, face, hit_index = _cast(scene, camera, directions)
    rng = np.random.default_rng([scene.seed, 0x5EED])
    hit = np.isfinite(depth)
    colour = np.empty((h * w, 3), dtype=np.float32)
    face_shade = np.array([0.82, 0.64, 1.0, 0.9], dtype=np.float32)  # x, y, z face; inside
    texture = 0.85 + 0.3 * _voxel_hash(hit_index[hit], scene.seed)
    shade = face_shade[face[hit]] * texture
    base = CLASS_COLORS[semantic[hit]] * shade[:, None]
    fog = (1.0 - np.exp(-depth[hit] / 90.0)).astype(np.float32)[:, None]
    colour[hit] = (1.0 - fog) * base + fog * _SKY_HORIZON
    elevation = np.clip(-directions[:, 1] * 3.0, 0.0, 1.0)[:, None].astype(np.float32)
    sky = (1.0 - elevation) * _SKY_HORIZON + elevation * _SKY_TOP
    colour[~hit] = sky[~hit]
    colour += rng.normal(0.0, 0.02, colour.shape).astype(np.float32)
    image = np.clip(colour, 0.0, 1.0).T.reshape(3, h, w)
    return image, depth.astype(np.float32).reshape(h, w), semantic.reshape(h, w)


def _voxel_hash(flat_index: np.ndarray, seed: int) -> np.ndarray:
    """A fixed pseudo-random value in [0, 1) per voxel, so texture sticks to the world."""
    x = flat_index.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    x ^= np.uint64((seed * 0x632BE59BD9B4E019) & 0xFFFFFFFFFFFFFFFF)
    x ^= x >> np.uint64(31)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(29)
    return ((x >> np.uint64(40)).astype(np.float64) / float(1 << 24)).astype(np.float32)


def visible_voxels(scene: Scene, camera: Camera, rays_per_voxel: float = 2.0,
                   surfaces: bool = True) -> np.ndarray:  # fmt: skip
    """Marks the voxels some camera ray reaches: free space along it and its first hit.

    Rays are cast on a pixel lattice fine enough that neighbouring rays are at most
    ``voxel_size / rays_per_voxel`` apart at the far corner of the grid (never coarser than
    one ray per pixel), so the mask does not depend on the image resolution beyond that.
    Rays are still a finite sample: far away they meet the ground only every few voxels.
    With ``surfaces`` (default) an occupied voxel also counts as seen when one of its faces
    looks towards the camera and borders a seen free voxel, as a denser camera would see it;
    without, only voxels the rays enter count.

    Returns
    -------
    (X, Y, Z) bool

    Examples
    --------
    >>> scene = make_scene(0, voxel_size=0.8)
    >>> seen = visible_voxels(scene, kitti_camera(downscale=8))
    >>> bool(seen[5, 32, 0]), bool(seen[0, 0, 7])  # road ahead seen; far left corner above not
    (True, False)
    """
    _check_scene_camera(scene, camera)
    if not np.isfinite(rays_per_voxel) or rays_per_voxel <= 0:
        raise ValueError(f"rays_per_voxel: {rays_per_voxel} is not a positive finite number")
    corner_range = float(np.linalg.norm(VOLUME_SIZE * np.array([1.0, 0.5, 1.0])))
    spacing = scene.voxel_size * camera.fx / (rays_per_voxel * corner_range)
    spacing = min(1.0, spacing)
    u = np.arange(0.0, camera.width - 1 + 1e-9, spacing)
    v = np.arange(0.0, camera.height - 1 + 1e-9, spacing)
    vv, uu = np.meshgrid(v, u, indexing="ij")
    seen = np.zeros(scene.labels.size, dtype=bool)
    _cast(scene, camera, camera.rays(uu.ravel(), vv.ravel()), seen=seen)
    seen = seen.reshape(scene.grid_shape)
    if surfaces:
        seen |= _facing_surfaces(scene, camera.cam_to_grid[:3, 3], seen)
    return seen


def _facing_surfaces(scene: Scene, eye: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Occupied voxels with a face towards the camera that borders a seen free voxel."""
    occupied = scene.labels != EMPTY
    seen_free = seen & ~occupied
    out = np.zeros_like(occupied)
    for axis in range(3):
        n = scene.grid_shape[axis]
        # Plane coordinate of the face between voxel i and i + 1 along this axis.
        planes = scene.origin[axis] + np.arange(1, n) * scene.voxel_size
        shape = [1, 1, 1]
        shape[axis] = n - 1
        upper_face_visible = (eye[axis] > planes).reshape(shape)  # camera on the +side
        lower, upper = [slice(None)] * 3, [slice(None)] * 3
        lower[axis], upper[axis] = slice(0, n - 1), slice(1, n)
        lower, upper = tuple(lower), tuple(upper)
        # Voxel i occupied, i + 1 seen free, camera beyond the face: i's +face is visible.
        out[lower] |= occupied[lower] & seen_free[upper] & upper_face_visible
        out[upper] |= occupied[upper] & seen_free[lower] & ~upper_face_visible
    return out


def labels_with_unseen(scene: Scene, camera: Camera, rays_per_voxel: float = 2.0,
                       surfaces: bool = True) -> np.ndarray:  # fmt: skip
    """The evaluation label volume: the scene's labels with never-seen voxels set to 255.

    Examples
    --------
    >>> scene = make_scene(0, voxel_size=0.8)
    >>> eval_labels = labels_with_unseen(scene, kitti_camera(downscale=8))
    >>> bool((eval_labels == 255).any()), bool((eval_labels[eval_labels != 255] < 20).all())
    (True, True)
    """
    seen = visible_voxels(scene, camera, rays_per_voxel, surfaces)
    out = scene.labels.copy()
    out[~seen] = 255
    return out


# --------------------------------------------------------------------------- depth error


@dataclass(frozen=True)
class DepthErrorModel:
    """The error of a "frozen" monocular depth network: d_hat = d + sigma * eps.

    ``sigma`` is heteroscedastic: ``sigma_profile(z)`` is J-shaped in depth (large very near,
    smallest at ``best_depth``, growing quadratically beyond), multiplied by up to
    ``1 + edge_gain`` at depth discontinuities and by ``thin_gain`` on thin-object classes.
    ``eps`` is white noise smoothed by a Gaussian of ``correlation_px`` pixels and rescaled to
    unit variance, so errors are spatially correlated like a network's. Rays that leave the
    grid (true depth inf) get the estimate ``far_depth`` with sigma ``sigma_profile(far_depth)``,
    as a network predicts "far" for the sky. Estimates are clipped at ``min_depth`` (> 0).

    Parameters
    ----------
    sigma_min : float
        sigma at ``best_depth`` (metres).
    best_depth : float
        Depth of the smallest error (metres).
    near_gain, far_gain : float
        Weights of the near term ``(best_depth/z - 1)^2`` (z < best_depth) and the far term
        ``((z - best_depth)/best_depth)^2`` (z > best_depth); both are smooth at best_depth.
    edge_gain : float
        sigma is multiplied by ``1 + edge_gain * w`` with edge weight w in [0, 1].
    edge_scale : float
        Relative non-affinity of inverse depth at which w reaches 1 - 1/e.
    thin_gain : float
        Multiplier for pixels whose class is in ``thin_classes``.
    thin_classes : tuple of int
        Default: bicycle, motorcycle, person, bicyclist, motorcyclist, trunk, pole, sign.
    correlation_px : float
        Standard deviation (pixels of the depth map) of the Gaussian smoothing the noise.
    far_depth, min_depth : float
        Estimate for rays without a hit; lower clip of estimates (metres).

    Examples
    --------
    >>> model = DepthErrorModel()
    >>> model.sigma_profile(np.array([3.0, 15.0, 40.0])).round(3).tolist()
    [0.84, 0.2, 0.894]
    """

    sigma_min: float = 0.2
    best_depth: float = 15.0
    near_gain: float = 0.04
    far_gain: float = 0.25
    edge_gain: float = 2.0
    edge_scale: float = 0.05
    thin_gain: float = 1.6
    thin_classes: tuple[int, ...] = (BICYCLE, MOTORCYCLE, PERSON, BICYCLIST, MOTORCYCLIST,
                                     TRUNK, POLE, TRAFFIC_SIGN)  # fmt: skip
    correlation_px: float = 2.0
    far_depth: float = 80.0
    min_depth: float = 0.1

    def __post_init__(self) -> None:
        for name in ("sigma_min", "best_depth", "far_depth", "min_depth", "edge_scale",
                     "thin_gain"):  # fmt: skip
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: {value} is not a positive finite number")
        for name in ("near_gain", "far_gain", "edge_gain", "correlation_px"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name}: {value} is not a non-negative finite number")

    def sigma_profile(self, z: np.ndarray) -> np.ndarray:
        """sigma (metres) as a function of true depth alone: J-shaped, minimum at best_depth.

        Examples
        --------
        >>> m = DepthErrorModel()
        >>> bool(m.sigma_profile(5.0) > m.sigma_profile(15.0) < m.sigma_profile(30.0))
        True
        """
        z = np.maximum(np.asarray(z, dtype=float), 1e-3)
        ratio = self.best_depth / z
        near = np.where(z < self.best_depth, (ratio - 1.0) ** 2, 0.0)
        far = np.where(z > self.best_depth, ((z - self.best_depth) / self.best_depth) ** 2, 0.0)
        return self.sigma_min + self.near_gain * near + self.far_gain * far

    def edge_weight(self, depth: np.ndarray) -> np.ndarray:
        """Depth-discontinuity weight in [0, 1] per pixel.

        Inverse depth of a plane is affine in (u, v), so its second differences vanish on
        every flat face and only boundaries between surfaces (and the sky) light up; the
        measure is ``max |second difference of 1/d| * d`` over rows and columns, spread by
        one pixel.

        Examples
        --------
        >>> d = np.full((5, 6), 10.0); d[:, 3:] = 20.0
        >>> (DepthErrorModel().edge_weight(d)[0] > 0.5).tolist()
        [False, True, True, True, True, False]
        """
        inverse = np.where(np.isfinite(depth), 1.0 / np.maximum(depth, 1e-6), 0.0)
        padded = np.pad(inverse, 1, mode="reflect", reflect_type="odd")
        second_u = np.abs(padded[1:-1, 2:] - 2.0 * padded[1:-1, 1:-1] + padded[1:-1, :-2])
        second_v = np.abs(padded[2:, 1:-1] - 2.0 * padded[1:-1, 1:-1] + padded[:-2, 1:-1])
        scale = np.maximum(inverse, ndimage.maximum_filter(inverse, size=3))
        with np.errstate(divide="ignore", invalid="ignore"):
            relative = np.where(scale > 0, np.maximum(second_u, second_v) / scale, 0.0)
        weight = 1.0 - np.exp(-relative / self.edge_scale)
        return ndimage.maximum_filter(weight, size=3)

    def sigma(self, depth: np.ndarray, semantic: np.ndarray) -> np.ndarray:
        """The true per-pixel sigma for a depth map and its class map (see class docstring)."""
        finite = np.isfinite(depth)
        profile = self.sigma_profile(np.where(finite, depth, self.far_depth))
        thin = np.isin(semantic, np.asarray(self.thin_classes))
        edge = np.where(finite, self.edge_weight(depth), 0.0)
        return profile * (1.0 + self.edge_gain * edge) * np.where(thin, self.thin_gain, 1.0)

    def unit_noise(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """Spatially correlated Gaussian noise with unit variance away from the borders."""
        white = rng.standard_normal(shape)
        if self.correlation_px == 0:
            return white
        smooth = ndimage.gaussian_filter(white, self.correlation_px, mode="reflect")
        # The variance of filtered white noise is the sum of the squared kernel weights.
        size = 2 * int(np.ceil(4 * self.correlation_px)) + 1
        impulse = np.zeros((size, size))
        impulse[size // 2, size // 2] = 1.0
        kernel = ndimage.gaussian_filter(impulse, self.correlation_px, mode="constant")
        return smooth / np.sqrt(np.sum(kernel**2))

    def sample(self, depth: np.ndarray, semantic: np.ndarray,
               rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Draws the frozen model's estimate for a true depth map.

        Parameters
        ----------
        depth : (H, W) float
            True camera depth, positive; ``inf`` where the ray has no hit.
        semantic : (H, W) int
            Class of the first hit per pixel (0..19).
        rng : numpy Generator or int seed

        Returns
        -------
        depth_hat : (H, W) float32
        sigma : (H, W) float32, the true standard deviation of ``depth_hat - depth``

        Examples
        --------
        >>> d = np.full((8, 8), 12.0)
        >>> d_hat, sigma = DepthErrorModel().sample(d, np.zeros((8, 8), int), rng=0)
        >>> d_hat.shape, bool((sigma > 0).all()), bool((d_hat > 0).all())
        ((8, 8), True, True)
        """
        depth = np.asarray(depth, dtype=float)
        semantic = np.asarray(semantic)
        if depth.ndim != 2:
            raise ValueError(f"depth: expected an (H, W) map, got shape {depth.shape}")
        if semantic.shape != depth.shape:
            raise ValueError(f"semantic: shape {semantic.shape} differs from depth {depth.shape}")
        bad = np.isnan(depth) | (depth <= 0) | (depth == -np.inf)
        if bad.any():
            pos = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"depth: value {depth[pos]} at {pos} is not positive (or inf)")
        if not np.issubdtype(semantic.dtype, np.integer):
            raise TypeError(f"semantic: expected integer classes, got dtype {semantic.dtype}")
        out_of_range = (semantic < 0) | (semantic >= N_CLASSES)
        if out_of_range.any():
            pos = tuple(int(i) for i in np.argwhere(out_of_range)[0])
            raise ValueError(f"semantic: value {semantic[pos]} at {pos} is outside 0..19")
        rng = np.random.default_rng(rng)
        sigma = self.sigma(depth, semantic)
        noise = self.unit_noise(depth.shape, rng)
        center = np.where(np.isfinite(depth), depth, self.far_depth)
        depth_hat = np.maximum(center + sigma * noise, self.min_depth)
        return depth_hat.astype(np.float32), sigma.astype(np.float32)


# --------------------------------------------------------------------------- frames


@dataclass
class Frame:
    """Everything the demo needs from one synthetic frame.

    ``labels_eval`` is the scene's label volume with never-seen voxels set to 255;
    ``depth`` is the true depth (inf without hit), ``depth_hat``/``sigma_true`` the frozen
    depth model's estimate and its true error scale.
    """

    scene: Scene
    camera: Camera
    image: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    depth_hat: np.ndarray
    sigma_true: np.ndarray
    labels_eval: np.ndarray


def make_frame(seed: int, voxel_size: float = 0.2, downscale: float = 4.0,
               error_model: DepthErrorModel | None = None) -> Frame:  # fmt: skip
    """Builds scene, camera, rendering, depth estimate and evaluation labels for one seed.

    Examples
    --------
    >>> frame = make_frame(2, voxel_size=0.8, downscale=16)
    >>> frame.image.shape, frame.labels_eval.shape
    ((3, 24, 78), (64, 64, 8))
    """
    scene = make_scene(seed, voxel_size=voxel_size)
    camera = kitti_camera(downscale=downscale)
    image, depth, semantic = render(scene, camera)
    model = DepthErrorModel() if error_model is None else error_model
    depth_hat, sigma = model.sample(depth, semantic, np.random.default_rng([scene.seed, 0xD]))
    labels_eval = labels_with_unseen(scene, camera)
    return Frame(scene, camera, image, depth, semantic, depth_hat, sigma, labels_eval)


def frame_stream(n_frames: int, seed: int, voxel_size: float = 0.2, downscale: float = 4.0,
                 error_model: DepthErrorModel | None = None) -> Iterator[Frame]:  # fmt: skip
    """Yields ``n_frames`` independent frames whose seeds derive from one seed.

    Examples
    --------
    >>> [f.depth.shape for f in frame_stream(2, seed=1, voxel_size=0.8, downscale=16)]
    [(24, 78), (24, 78)]
    """
    for frame_seed in _derived_seeds(n_frames, seed):
        yield make_frame(frame_seed, voxel_size, downscale, error_model)
