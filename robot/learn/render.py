"""Rendering labelled frames from the simulated worlds: what ``robot dataset`` writes.

One *episode* is a world and a seed. The seed draws a randomised variant of the world
(:func:`variant_spec`: each room's wall and floor from its kind's palette, recoloured; wall
heights; obstacle colours; walkers frozen somewhere along their routes; a few extra obstacles
in free floor), builds it in MuJoCo, and then takes frames from poses the robot could be in
(:func:`sample_pose`: on and near the tape, facing an obstacle 0.2-3 m ahead, anywhere free),
each with its own lighting and camera jitter, sensor noise and blur, and, for a fraction of
the frames, the augmentations of paper 000 (gamma, logarithmic transform, blur, rotation,
translation). ``docs/datasets.md`` describes the format and the choices.

Rendering uses the engine's offscreen renderer (its own GL context, MuJoCo's ``mjr_render``)
on a :class:`~drivers.sim.engine.SimWorld` built without one: one colour render and one
segmentation render a frame, the segmentation giving each pixel's geom id (the obstacle
instances) as well as its label.

Pixel coordinates in the records are continuous image coordinates (the image spans
``[0, width]``; pixel index ``u`` covers ``[u, u + 1]``), the convention of
:class:`robot.geometry.PinholeCamera`; :meth:`robot.geometry.GroundPlane.pixel_to_floor`
takes pixel indices, so pass ``u - 0.5``.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.sim.body import RobotBody
from drivers.sim.mjcf import CAMERA, GROUP_FLOOR, GROUP_ROBOT, GROUP_TAPE, GROUP_WORLD, LABELS
from drivers.sim.world import (
    DEFAULT_OBSTACLE_COLOURS,
    ROOM_KIND_PALETTES,
    WALL_THICKNESS_M,
    Obstacle,
    Shape2D,
    TexturePreset,
    WorldSpec,
    obstacle_shape,
    shape_distance,
    wall_shape,
)
from robot.errors import UsageError

if TYPE_CHECKING:
    from drivers.sim.engine import GLSurface

#: obstacle classes a dataset labels (the detector's and classifier's classes), in label order
OBSTACLE_CLASSES: tuple[str, ...] = ("box", "bin", "chair", "person")
#: what each obstacle class is coloured like in a randomised world (one drawn per obstacle,
#: then jittered): the classes keep apart in colour as well as in shape, as a room kind does
#: in texture: cardboard for boxes, neutral greys for bins, reds for chairs, clothing for people
CLASS_COLOURS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "box": ((0.66, 0.50, 0.32), (0.72, 0.58, 0.40), (0.58, 0.43, 0.27), (0.78, 0.66, 0.48)),
    "bin": ((0.30, 0.33, 0.36), (0.20, 0.21, 0.22), (0.45, 0.47, 0.50), (0.26, 0.30, 0.38)),
    "chair": ((0.55, 0.16, 0.14), (0.70, 0.22, 0.12), (0.42, 0.10, 0.16), (0.78, 0.34, 0.10)),
    "person": ((0.36, 0.44, 0.30), (0.20, 0.50, 0.48), (0.42, 0.30, 0.56), (0.80, 0.72, 0.22), (0.24, 0.52, 0.24)),
}
#: class probabilities of the extra obstacles a randomised world scatters
EXTRA_CLASS_MIX: tuple[float, ...] = (0.2, 0.2, 0.35, 0.25)
#: an obstacle with fewer visible pixels than this gets no record (it stays in the label image)
MIN_OBJECT_PIXELS = 20
#: the robot's disc keeps this much clearance from walls and obstacles in a sampled pose
POSE_CLEARANCE_M = 0.03
#: distance range (from the camera to the obstacle's near edge) of obstacle-facing poses
FACING_RANGE_M = (0.2, 3.0)
#: share of the poses: on and near the tape, facing an obstacle, anywhere free
POSE_MIX = (0.45, 0.35, 0.20)

# domain randomisation ranges (every frame)
LIGHT_LEVEL = (0.35, 1.5)
CAMERA_HEIGHT_JITTER_M = 0.01
CAMERA_PITCH_JITTER_DEG = 2.0
NOISE_SIGMA_DN = (0.5, 4.0)
SENSOR_BLUR_SIGMA_PX = (0.0, 0.7)
# augmentations of paper 000 (a fraction of the frames)
GAMMA_RANGE = (0.6, 1.6)
AUG_BLUR_SIGMA_PX = (1.0, 2.0)
ROTATE_MAX_DEG = 10.0
TRANSLATE_MAX_FRACTION = 0.1


@dataclass(frozen=True)
class Camera:
    """The rendered camera of one frame: intrinsics (continuous coordinates) and mounting."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    height_m: float
    pitch_deg: float
    x_m: float

    def as_dict(self) -> dict[str, float]:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in dataclasses.asdict(self).items()}

    def project(self, x_fwd: np.ndarray, y_left: np.ndarray, z_up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image points (u, v) and depth along the optical axis of robot-frame points."""
        s, c = math.sin(math.radians(self.pitch_deg)), math.cos(math.radians(self.pitch_deg))
        dx, dy, dz = np.asarray(x_fwd) - self.x_m, np.asarray(y_left), np.asarray(z_up) - self.height_m
        depth = c * dx - s * dz  # along forward = (c, 0, -s)
        right = -dy
        down = -s * dx - c * dz
        safe = np.where(np.abs(depth) > 1e-9, depth, 1e-9)
        return self.cx + self.fx * right / safe, self.cy + self.fy * down / safe, depth

    def floor_ray(self, u: float, v: float) -> tuple[float, float, float, float] | None:
        """Plan-view ray (x0, y0, dx, dy) in the robot frame of image point (u, v), from the
        camera, with (dx, dy) a unit vector; ``None`` if the pixel's ray points straight up or down."""
        s, c = math.sin(math.radians(self.pitch_deg)), math.cos(math.radians(self.pitch_deg))
        xc, yc = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        rx, ry = c - yc * s, -xc
        norm = math.hypot(rx, ry)
        if norm < 1e-9:
            return None
        return self.x_m, 0.0, rx / norm, ry / norm


def nominal_camera(body: RobotBody) -> Camera:
    """The camera MuJoCo renders for ``body``: square pixels, vertical field of view as set
    (MuJoCo derives the horizontal one from the aspect ratio), principal point centred."""
    fy = (body.camera_height_px / 2) / math.tan(math.radians(body.camera_vfov_deg) / 2)
    return Camera(body.camera_width_px, body.camera_height_px, fy, fy, body.camera_width_px / 2,
                  body.camera_height_px / 2, body.camera_height_m, body.camera_pitch_deg, body.camera_x_m)


def episode_rng(world: str, seed: int) -> np.random.Generator:
    """The random stream of one episode: the same for the same world name and seed."""
    return np.random.default_rng([int(seed), zlib.crc32(world.encode())])


# ---------------------------------------------------------------------------------------
# randomised worlds


def _jitter_colour(rgb: Sequence[float], rng: np.random.Generator, brightness: float, tint: float) -> tuple[float, float, float]:
    scale = rng.uniform(1 - brightness, 1 + brightness) * rng.uniform(1 - tint, 1 + tint, 3)
    out = np.clip(np.asarray(rgb) * scale, 0.0, 1.0)
    return float(out[0]), float(out[1]), float(out[2])


def _recoloured(preset: TexturePreset, rng: np.random.Generator) -> TexturePreset:
    """``preset`` with its colours moved together (brightness +-12 %, per-channel tint +-5 %)."""
    scale = rng.uniform(0.88, 1.12) * rng.uniform(0.95, 1.05, 3)

    def apply(rgb: tuple[float, float, float]) -> tuple[float, float, float]:
        out = np.clip(np.asarray(rgb) * scale, 0.0, 1.0)
        return float(out[0]), float(out[1]), float(out[2])

    return dataclasses.replace(preset, rgb1=apply(preset.rgb1), rgb2=apply(preset.rgb2), markrgb=apply(preset.markrgb))


def room_kinds(spec: WorldSpec) -> dict[str, str]:
    """Room name -> kind; a dataset needs every room's ``kind`` (UsageError naming the room)."""
    kinds: dict[str, str] = {}
    for i, room in enumerate(spec.rooms):
        if room.kind is None:
            raise UsageError(
                f"{spec.file}: `rooms[{i}].kind` is missing for room {room.name!r}; a dataset labels every room "
                f"with its kind, one of {', '.join(ROOM_KIND_PALETTES)} (docs/worlds.md)")
        kinds[room.name] = room.kind
    return kinds


def _class_colour(cls: str, fallback: tuple[float, float, float], rng: np.random.Generator) -> tuple[float, float, float]:
    choices = CLASS_COLOURS.get(cls)
    base = choices[int(rng.integers(len(choices)))] if choices else fallback
    return _jitter_colour(base, rng, 0.2, 0.06)


def _random_obstacle(cls: str, name: str, at: tuple[float, float], rng: np.random.Generator) -> Obstacle:
    colour = _class_colour(cls, DEFAULT_OBSTACLE_COLOURS.get(cls, (0.5, 0.5, 0.5)), rng)
    if cls == "box":
        size = (rng.uniform(0.25, 0.8), rng.uniform(0.25, 0.8), rng.uniform(0.2, 0.8))
        return Obstacle(name=name, cls=cls, shape="box", at=at, size_m=size, yaw_deg=rng.uniform(-45, 45), colour=colour)
    if cls == "chair":
        side = rng.uniform(0.40, 0.50)
        size = (side, side * rng.uniform(0.95, 1.05), rng.uniform(0.80, 0.95))
        return Obstacle(name=name, cls=cls, shape="box", at=at, size_m=size, yaw_deg=rng.uniform(-45, 45), colour=colour)
    if cls == "bin":
        return Obstacle(name=name, cls=cls, shape="cylinder", at=at, radius_m=rng.uniform(0.10, 0.22),
                        height_m=rng.uniform(0.35, 0.70), colour=colour)
    return Obstacle(name=name, cls=cls, shape="cylinder", at=at, radius_m=rng.uniform(0.18, 0.25),
                    height_m=rng.uniform(1.5, 1.9), colour=colour)


def _fits(spec_walls: Sequence[Shape2D], placed: Sequence[Shape2D], shape: Shape2D, margin: float) -> bool:
    return all(shape_distance(shape, w) > margin for w in spec_walls) and all(
        shape_distance(shape, o) > margin for o in placed)


def _tape_distance(spec: WorldSpec, shape: Shape2D) -> float:
    """Gap between ``shape`` and the tape polyline."""
    pts = spec.path.points
    return min(shape_distance(shape, Shape2D((a, b), 0.0)) for a, b in zip(pts, pts[1:], strict=False))


def variant_spec(spec: WorldSpec, rng: np.random.Generator, *, extra_obstacles: tuple[int, int] = (3, 7),
                 keep_looks: bool = False) -> WorldSpec:
    """A randomised variant of ``spec`` for one episode (see the module docstring).

    A room keeps its file's texture with probability 0.5 when that preset is in its kind's
    palette, and otherwise draws one from the palette; either way the colours are jittered.
    With ``keep_looks`` the episode is another visit to the same building: the rooms keep the
    file's walls, floors and wall heights and its obstacles their colours; the walkers, the
    extra clutter (and, per frame, the light, the camera and the sensor) still change.
    """
    kinds = room_kinds(spec)
    extra: list[tuple[str, TexturePreset]] = []
    rooms = []
    for i, room in enumerate(spec.rooms):
        if keep_looks:
            rooms.append(room)
            continue
        palette = ROOM_KIND_PALETTES[kinds[room.name]]
        picks = []
        for part, current, choices in (("wall", room.wall_texture, palette.walls), ("floor", room.floor_texture, palette.floors)):
            base = current if current in choices and rng.random() < 0.5 else str(rng.choice(choices))
            name = f"{base}@{part}{i}"
            extra.append((name, _recoloured(spec.texture(base), rng)))
            picks.append(name)
        rooms.append(dataclasses.replace(room, wall_texture=picks[0], floor_texture=picks[1],
                                         wall_height_m=float(rng.uniform(*palette.wall_height_m))))
    obstacles: list[Obstacle] = []
    for ob in spec.obstacles:
        colour = ob.colour if keep_looks else _class_colour(ob.cls, ob.colour, rng)
        at = ob.position_at(float(rng.uniform(0.0, 120.0))) if ob.moving else ob.at
        obstacles.append(Obstacle(name=ob.name, cls=ob.cls, shape=ob.shape, at=at, yaw_deg=ob.yaw_deg, colour=colour,
                                  size_m=ob.size_m, radius_m=ob.radius_m, height_m=None if ob.shape == "box" else ob.height_m))
    walls = [wall_shape(w) for w in spec.walls]
    placed = [obstacle_shape(o) for o in obstacles]
    keep_clear = [Shape2D((spec.start.at,), 0.3)]
    n_extra = int(rng.integers(extra_obstacles[0], extra_obstacles[1] + 1))
    for k in range(n_extra):
        # the worlds' own obstacles are mostly boxes and bins: the extras lean to chairs and people
        cls = str(rng.choice(OBSTACLE_CLASSES, p=EXTRA_CLASS_MIX))
        for _attempt in range(30):
            room = spec.rooms[int(rng.integers(len(spec.rooms)))]
            x0, y0, x1, y1 = room.footprint
            at = (float(rng.uniform(x0 + 0.3, x1 - 0.3)), float(rng.uniform(y0 + 0.3, y1 - 0.3)))
            candidate = _random_obstacle(cls, f"extra {k + 1}", at, rng)
            shape = obstacle_shape(candidate)
            # clear of walls and obstacles, and 0.35 m off the tape so the route stays drivable
            if _fits(walls, placed, shape, 0.25) and _tape_distance(spec, shape) > 0.35 and all(
                    shape_distance(shape, s) > 0.0 for s in keep_clear):
                obstacles.append(candidate)
                placed.append(shape)
                break
    return dataclasses.replace(spec, rooms=tuple(rooms), obstacles=tuple(obstacles), lighting=(), extra_textures=tuple(extra))


# ---------------------------------------------------------------------------------------
# poses


def _free(spec: WorldSpec, walls: Sequence[Shape2D], obstacles: Sequence[Shape2D], x: float, y: float, radius: float) -> bool:
    if spec.room_at(x, y) is None:
        return False
    disc = Shape2D(((x, y),), radius + POSE_CLEARANCE_M)
    return all(shape_distance(disc, w) > 0 for w in walls) and all(shape_distance(disc, o) > 0 for o in obstacles)


def _point_on_path(points: Sequence[tuple[float, float]], s: float) -> tuple[float, float, float]:
    """(x, y, heading) at arc length ``s`` along the polyline."""
    for a, b in zip(points, points[1:], strict=False):
        length = math.dist(a, b)
        if length <= 0:
            continue
        if s <= length:
            f = s / length
            return a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), math.atan2(b[1] - a[1], b[0] - a[0])
        s -= length
    a, b = points[-2], points[-1]
    return b[0], b[1], math.atan2(b[1] - a[1], b[0] - a[0])


def _tape_in_room(points: Sequence[tuple[float, float]], room: Any, step_m: float = 0.05) -> list[tuple[float, float, float]]:
    """Points (x, y, heading) every ``step_m`` along the tape that lie in ``room``."""
    out = []
    for a, b in zip(points, points[1:], strict=False):
        length = math.dist(a, b)
        heading = math.atan2(b[1] - a[1], b[0] - a[0])
        for f in np.arange(0.0, 1.0, step_m / length) if length > 0 else ():
            x, y = a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])
            if room.contains(x, y):
                out.append((x, y, heading))
    return out


def sample_pose(spec: WorldSpec, body: RobotBody, rng: np.random.Generator,
                kinds: dict[str, str] | None = None) -> tuple[float, float, float, str]:
    """A free pose (x, y, yaw_rad) and how it was drawn: ``"tape"``, ``"facing"`` or ``"free"``.

    With ``kinds`` (room name -> kind) the room is drawn so that every kind of the world is
    equally likely (then a room of that kind, by area), which balances the place classes;
    without, by area. The pose is then drawn in that room: on or near its stretch of tape,
    facing one of its obstacles, or anywhere free in it.
    """
    walls = [wall_shape(w) for w in spec.walls]
    obstacles = [obstacle_shape(o) for o in spec.obstacles]
    radius = body.radius_m
    areas = np.array([r.size_m[0] * r.size_m[1] for r in spec.rooms])
    if kinds:
        per_kind: dict[str, float] = {}
        for room, area in zip(spec.rooms, areas, strict=True):
            per_kind[kinds[room.name]] = per_kind.get(kinds[room.name], 0.0) + area
        weights = np.array([area / per_kind[kinds[r.name]] for r, area in zip(spec.rooms, areas, strict=True)])
    else:
        weights = areas
    weights = weights / weights.sum()
    wanted = str(rng.choice(("tape", "facing", "free"), p=POSE_MIX))
    chosen = spec.rooms[int(rng.choice(len(spec.rooms), p=weights))]
    for attempt in range(300):
        # keep to the drawn room and kind of pose (a crowded room or a facing pose often lands
        # inside something), and only late give up on them
        mode = wanted if attempt < 150 else "free"
        room = chosen if attempt < 250 else spec.rooms[int(rng.choice(len(spec.rooms), p=weights))]
        tape = _tape_in_room(spec.path.points, room) if mode == "tape" else []
        mine = [o for o in spec.obstacles if room.contains(*o.at)] if mode == "facing" else []
        if tape:
            x, y, heading = tape[int(rng.integers(len(tape)))]
            offset = float(np.clip(rng.normal(0.0, 0.08), -0.25, 0.25))
            x, y = x - math.sin(heading) * offset, y + math.cos(heading) * offset
            yaw = heading + math.radians(float(rng.normal(0.0, 15.0))) + (math.pi if rng.random() < 0.15 else 0.0)
        elif mine:
            ob = mine[int(rng.integers(len(mine)))]
            distance = float(rng.uniform(*FACING_RANGE_M))
            bearing = float(rng.uniform(-math.pi, math.pi))
            # near edge of the footprint along the bearing, roughly: the bounding radius
            reach = distance + ob.plan_radius_m * 0.8 + body.camera_x_m
            x, y = ob.at[0] - reach * math.cos(bearing), ob.at[1] - reach * math.sin(bearing)
            yaw = bearing + math.radians(float(rng.uniform(-22.0, 22.0)))
            mode = "facing"
        else:
            x0, y0, x1, y1 = room.footprint
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            yaw = float(rng.uniform(-math.pi, math.pi))
            mode = "free"
        # in the drawn room (a facing pose must not look at its obstacle through a wall)
        if room.contains(x, y) and _free(spec, walls, obstacles, x, y, radius):
            return x, y, math.atan2(math.sin(yaw), math.cos(yaw)), mode
    raise RuntimeError(f"{spec.file}: found no free pose for the robot in 300 draws")


# ---------------------------------------------------------------------------------------
# ground truth of a frame


def footprint_robot_frame(ob: Obstacle, pose: tuple[float, float, float], at: tuple[float, float] | None = None) -> Shape2D:
    """The obstacle's plan-view footprint in the frame of the robot at ``pose`` (world x, y,
    yaw); ``at`` is where the obstacle stands (default: its ``at``)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    shape = obstacle_shape(ob, at)
    pts = tuple((c * (px - x) + s * (py - y), -s * (px - x) + c * (py - y)) for px, py in shape.points)
    return Shape2D(pts, shape.radius_m)


def ray_footprint_point(shape: Shape2D, ray: tuple[float, float, float, float]) -> tuple[float, float]:
    """Where the plan-view ``ray`` first enters the footprint ``shape`` (a polygon or a disc);
    when it misses, the footprint point nearest the ray."""
    ox, oy, dx, dy = ray
    if shape.radius_m > 0:  # disc
        (cx, cy), r = shape.points[0], shape.radius_m
        t_mid = (cx - ox) * dx + (cy - oy) * dy
        px, py = ox + t_mid * dx, oy + t_mid * dy
        miss2 = (px - cx) ** 2 + (py - cy) ** 2
        if miss2 <= r * r and t_mid > 0:
            t = t_mid - math.sqrt(r * r - miss2)
            return ox + t * dx, oy + t * dy
        dist = math.sqrt(miss2) or 1e-9
        return cx + (px - cx) * r / dist, cy + (py - cy) * r / dist
    best_t = math.inf
    pts = shape.points
    for i in range(len(pts)):
        (ax, ay), (bx, by) = pts[i], pts[(i + 1) % len(pts)]
        ex, ey = bx - ax, by - ay
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            continue
        t = ((ax - ox) * ey - (ay - oy) * ex) / den
        f = ((ax - ox) * dy - (ay - oy) * dx) / den
        if t > 0 and -1e-9 <= f <= 1 + 1e-9:
            best_t = min(best_t, t)
    if math.isfinite(best_t):
        return ox + best_t * dx, oy + best_t * dy
    # nearest footprint point to the ray: the vertex or edge point closest to the line ahead
    best: tuple[float, tuple[float, float]] = (math.inf, pts[0])
    for i in range(len(pts)):
        (ax, ay), (bx, by) = pts[i], pts[(i + 1) % len(pts)]
        for f in np.linspace(0.0, 1.0, 9):
            px, py = ax + f * (bx - ax), ay + f * (by - ay)
            t = max((px - ox) * dx + (py - oy) * dy, 0.0)
            d = math.hypot(px - (ox + t * dx), py - (oy + t * dy))
            if d < best[0]:
                best = (d, (px, py))
    return best[1]


def _silhouette_area(ob: Obstacle, pose: tuple[float, float, float], cam: Camera) -> float:
    """Image area (px^2) of the obstacle's projected convex silhouette, ignoring occlusion
    and the image borders (points closer than 2 cm in depth are pushed to 2 cm)."""
    import cv2

    shape = footprint_robot_frame(ob, pose)
    if shape.radius_m > 0:
        (cx, cy), r = shape.points[0], shape.radius_m
        a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        xy = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)
    else:
        xy = np.asarray(shape.points)
    height = ob.height_m or 0.0
    pts = np.concatenate([np.c_[xy, np.zeros(len(xy))], np.c_[xy, np.full(len(xy), height)]])
    s, c = math.sin(math.radians(cam.pitch_deg)), math.cos(math.radians(cam.pitch_deg))
    dx, dy, dz = pts[:, 0] - cam.x_m, pts[:, 1], pts[:, 2] - cam.height_m
    depth = np.maximum(c * dx - s * dz, 0.02)
    u = cam.cx + cam.fx * (-dy) / depth
    v = cam.cy + cam.fy * (-s * dx - c * dz) / depth
    hull = cv2.convexHull(np.stack([u, v], axis=1).astype(np.float32))
    return float(cv2.contourArea(hull))


def frame_objects(spec: WorldSpec, geom_ids: np.ndarray, obstacle_geoms: dict[int, Obstacle],
                  pose: tuple[float, float, float], cam: Camera) -> tuple[list[dict[str, Any]], np.ndarray]:
    """The object records of a frame and its instance image (0 none, k the k-th record).

    One record per obstacle, whatever number of geoms draws it (a chair's legs, seat and
    backrest, a person's legs, body and head are one object: what a detector should box).
    ``bbox`` is the visible part [x0, y0, x1, y1] in continuous coordinates; ``floor_m`` is
    where the plan-view ray of the box's bottom-centre enters the obstacle's footprint (the
    floor point a box's bottom-centre looks at), ``contact_px`` its image point.
    """
    instances = np.zeros(geom_ids.shape, dtype=np.uint8)
    records: list[dict[str, Any]] = []
    parts: dict[str, list[int]] = {}
    by_name: dict[str, Obstacle] = {}
    for gid in np.unique(geom_ids).tolist():
        ob = obstacle_geoms.get(int(gid))
        if ob is not None and ob.cls in OBSTACLE_CLASSES:
            parts.setdefault(ob.name, []).append(int(gid))
            by_name[ob.name] = ob
    for name, gids in parts.items():
        ob = by_name[name]
        mask = np.isin(geom_ids, gids)
        count = int(mask.sum())
        if count < MIN_OBJECT_PIXELS or len(records) >= 254:
            continue
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        x0, x1, y0, y1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
        ray = cam.floor_ray((x0 + x1) / 2, float(y1))
        footprint = footprint_robot_frame(ob, pose)
        fx_m, fy_m = ray_footprint_point(footprint, ray) if ray is not None else footprint.points[0]
        u, v, _ = cam.project(np.array([fx_m]), np.array([fy_m]), np.array([0.0]))
        area = _silhouette_area(ob, pose, cam)
        w, h = geom_ids.shape[1], geom_ids.shape[0]
        records.append({
            "class": ob.cls,
            "name": ob.name,
            "bbox": [x0, y0, x1, y1],
            "contact_px": [round(float(u[0]), 3), round(float(v[0]), 3)],
            "floor_m": [round(fx_m, 4), round(fy_m, 4)],
            "visible": float(f"{min(1.0, count / area):.4g}") if area > 0 else 1.0,
            # cut by the left, right or bottom border: the box's bottom-centre may miss the contact point
            # (the top is cut in most frames at this camera height and does not count)
            "truncated": bool(x0 == 0 or x1 == w or y1 == h),
            "pixels": count,
        })
        instances[mask] = len(records)
    return records, instances


# ---------------------------------------------------------------------------------------
# image effects


def _gauss_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    if sigma <= 0.05:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def sensor_effects(rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, float]]:
    """Every frame: optical blur and sensor noise (Gaussian, in 8-bit numbers)."""
    blur = float(rng.uniform(*SENSOR_BLUR_SIGMA_PX)) if rng.random() < 0.6 else 0.0
    noise = float(rng.uniform(*NOISE_SIGMA_DN))
    out = _gauss_blur(rgb, blur).astype(np.float32)
    out += rng.normal(0.0, noise, out.shape).astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), {"blur_sigma_px": round(blur, 3), "noise_sigma": round(noise, 3)}


def augment_frame(rgb: np.ndarray, labels: np.ndarray, instances: np.ndarray, objects: list[dict[str, Any]],
                  rng: np.random.Generator, fraction: float) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]], dict[str, Any]]:
    """Paper 000's augmentations on a ``fraction`` of the frames; the returned ``augment``
    record says what was applied. Rotation and translation move labels, boxes and
    ``contact_px`` with the image (boxes are re-measured from the moved instance masks, objects
    pushed out of view are dropped) and set ``geometric``: such frames no longer have the
    frame's camera geometry, so position training leaves them out."""
    import cv2

    record: dict[str, Any] = {"gamma": None, "log": False, "blur_sigma_px": 0.0, "rotate_deg": 0.0,
                              "translate_px": [0.0, 0.0], "geometric": False}
    if rng.random() >= fraction:
        return rgb, labels, objects, record
    # at least one effect, each drawn independently
    while True:
        use = {k: rng.random() < p for k, p in (("gamma", 0.45), ("log", 0.2), ("blur", 0.3), ("rotate", 0.25), ("translate", 0.25))}
        if any(use.values()):
            break
    img = rgb.astype(np.float32) / 255.0
    if use["gamma"]:
        gamma = float(rng.uniform(*GAMMA_RANGE))
        img = img ** gamma
        record["gamma"] = round(gamma, 3)
    if use["log"]:
        img = np.log1p(img * 255.0) / math.log(256.0)
        record["log"] = True
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if use["blur"]:
        sigma = float(rng.uniform(*AUG_BLUR_SIGMA_PX))
        out = _gauss_blur(out, sigma)
        record["blur_sigma_px"] = round(sigma, 3)
    if use["rotate"] or use["translate"]:
        h, w = labels.shape
        angle = float(rng.uniform(-ROTATE_MAX_DEG, ROTATE_MAX_DEG)) if use["rotate"] else 0.0
        tx = float(rng.uniform(-1, 1) * TRANSLATE_MAX_FRACTION * w) if use["translate"] else 0.0
        ty = float(rng.uniform(-1, 1) * TRANSLATE_MAX_FRACTION * h) if use["translate"] else 0.0
        # OpenCV's warp maps pixel centres (integer coordinates): rotate about the image centre
        m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle, 1.0)
        m[:, 2] += (tx, ty)
        out = cv2.warpAffine(out, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        labels = cv2.warpAffine(labels, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=LABELS["background"])
        moved = cv2.warpAffine(instances, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        kept = []
        for k, ob in enumerate(objects, start=1):
            mask = moved == k
            count = int(mask.sum())
            if count < MIN_OBJECT_PIXELS:
                continue
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            x0, x1, y0, y1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
            cu, cv_ = ob["contact_px"]
            # continuous -> centre-based coordinates for the matrix, and back
            mu = m[0, 0] * (cu - 0.5) + m[0, 1] * (cv_ - 0.5) + m[0, 2] + 0.5
            mv = m[1, 0] * (cu - 0.5) + m[1, 1] * (cv_ - 0.5) + m[1, 2] + 0.5
            kept.append({**ob, "bbox": [x0, y0, x1, y1], "contact_px": [round(mu, 3), round(mv, 3)],
                         "visible": float(f"{min(1.0, ob['visible'] * count / max(ob['pixels'], 1)):.4g}"),
                         "truncated": bool(ob["truncated"] or x0 == 0 or x1 == w or y1 == h), "pixels": count})
        objects = kept
        record.update(rotate_deg=round(angle, 3), translate_px=[round(tx, 2), round(ty, 2)], geometric=True)
    return out, labels, objects, record


# ---------------------------------------------------------------------------------------
# the episode renderer


def _camera_quat(mj: Any, pitch_deg: float) -> np.ndarray:
    p = math.radians(pitch_deg)
    x = np.array([0.0, -1.0, 0.0])
    y = np.array([math.sin(p), 0.0, math.cos(p)])
    z = np.cross(x, y)
    mat = np.stack([x, y, z], axis=1)  # columns are the camera axes in the body frame
    quat = np.zeros(4)
    mj.mju_mat2Quat(quat, mat.ravel())
    return quat


def _offscreen(mj: Any, model: Any, width: int, height: int, surface: GLSurface | None = None) -> Any:
    """The engine's offscreen renderer in ``surface`` or on its own GL context, from the
    backend SimWorld uses (``MUJOCO_GL`` if set, else the probed one), whoever imported
    mujoco first."""
    from drivers.sim.engine import open_offscreen

    return open_offscreen(mj, model, width, height, surface)


@dataclass
class Frame:
    rgb: np.ndarray
    labels: np.ndarray
    record: dict[str, Any]


class EpisodeRenderer:
    """Renders the frames of one (world, seed) episode; use as a context manager.

    ``surface`` (:func:`drivers.sim.engine.open_gl_surface`) is a GL context to draw in that
    outlives the episode: a run of many episodes keeps one and saves the fresh context's
    first-model cost (about 0.18 s with Mesa) on every episode after the first. The pixels are
    the same either way.
    """

    def __init__(
        self, spec: WorldSpec, body: RobotBody, seed: int, *, augment_fraction: float = 0.4,
        height_jitter_m: float = CAMERA_HEIGHT_JITTER_M, pitch_jitter_deg: float = CAMERA_PITCH_JITTER_DEG,
        keep_looks: bool = False, surface: GLSurface | None = None,
    ) -> None:
        from drivers.sim.engine import SimWorld

        self.height_jitter_m = height_jitter_m
        self.pitch_jitter_deg = pitch_jitter_deg
        self.world = spec.name
        self.seed = seed
        self.body = body
        self.rng = episode_rng(spec.name, seed)
        self.augment_fraction = augment_fraction
        self.kinds = room_kinds(spec)
        self.spec = variant_spec(spec, self.rng, keep_looks=keep_looks)
        self.sim = SimWorld(self.spec, body, seed=seed, render=False, wheel_noise=0.0)
        import mujoco

        self._mj = mujoco
        m = self.sim.model
        self._renderer = _offscreen(mujoco, m, body.camera_width_px, body.camera_height_px, surface)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        self._option.geomgroup[[GROUP_WORLD, GROUP_ROBOT, GROUP_TAPE, GROUP_FLOOR]] = 1
        self._option.sitegroup[:] = 0
        self._cam_id = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA))
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = self._cam_id
        self._cam_pos = m.cam_pos[self._cam_id].copy()
        self._light_diffuse = m.light_diffuse.copy()
        self._light_dir = m.light_dir.copy()
        self._ambient = np.array(m.vis.headlight.ambient, dtype=np.float64)
        self._head_diffuse = np.array(m.vis.headlight.diffuse, dtype=np.float64)
        # geom id -> label and obstacle
        self._label_lut = np.zeros(m.ngeom + 1, dtype=np.uint8)
        for name, label in self.sim.mjcf.geom_labels.items():
            self._label_lut[int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)) + 1] = label
        by_name = {o.name: o for o in self.spec.obstacles}
        self._obstacle_geoms = {
            int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, geom)): by_name[obj]
            for geom, obj in self.sim.mjcf.geom_objects.items() if obj in by_name}
        self.nominal = nominal_camera(body)
        self._count = 0

    def close(self) -> None:
        self._renderer.close()
        self.sim.close()

    def __enter__(self) -> EpisodeRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _set_camera(self, height_m: float, pitch_deg: float) -> Camera:
        m = self.sim.model
        m.cam_pos[self._cam_id] = (self._cam_pos[0], self._cam_pos[1], height_m - self.body.wheel_radius_m)
        m.cam_quat[self._cam_id] = _camera_quat(self._mj, pitch_deg)
        return dataclasses.replace(self.nominal, height_m=height_m, pitch_deg=pitch_deg)

    def _set_lighting(self) -> dict[str, Any]:
        rng, m = self.rng, self.sim.model
        level = float(rng.uniform(*LIGHT_LEVEL))
        warmth = float(rng.uniform(-1.0, 1.0))  # -1 cool daylight, +1 warm tungsten
        colour = np.array([1.0 + 0.12 * warmth, 1.0, 1.0 - 0.15 * warmth])
        colour /= colour.mean()
        m.light_diffuse[:] = self._light_diffuse * level * colour
        m.vis.headlight.ambient[:] = self._ambient * level * colour
        m.vis.headlight.diffuse[:] = self._head_diffuse * level * colour
        sun = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
        m.light_dir[0] = sun / np.linalg.norm(sun)
        return {"level": round(level, 3), "colour": [round(float(c), 3) for c in colour],
                "sun_dir": [round(float(c), 3) for c in m.light_dir[0]]}

    def render(self) -> Frame:
        """The next frame of the episode."""
        rng = self.rng
        x, y, yaw, mode = sample_pose(self.spec, self.body, rng, self.kinds)
        cam = self._set_camera(self.body.camera_height_m + float(rng.uniform(-1, 1) * self.height_jitter_m),
                               self.body.camera_pitch_deg + float(rng.uniform(-1, 1) * self.pitch_jitter_deg))
        lighting = self._set_lighting()
        self.sim.place_robot(x, y, yaw)
        r = self._renderer
        rgb = r.render(self.sim.data, self._option, self._camera)
        objid, objtype = r.segment_geoms(r.render(self.sim.data, self._option, self._camera, segment=True))
        objid = objid.astype(np.int64)
        objid[objtype != int(self._mj.mjtObj.mjOBJ_GEOM)] = -1
        labels = self._label_lut[objid + 1]
        pose = (x, y, yaw)
        objects, instances = frame_objects(self.spec, objid, self._obstacle_geoms, pose, cam)
        rgb, sensor = sensor_effects(rgb, rng)
        rgb, labels, objects, augment = augment_frame(rgb, labels, instances, objects, rng, self.augment_fraction)
        room = self.spec.room_at(x, y)
        assert room is not None
        k = self._count
        self._count += 1
        record = {
            "frame": f"{k:06d}", "t": round(k / self.body.camera_fps, 4), "world": self.world,
            "room": f"{self.world}/{room}", "place": self.kinds[room],
            "pose": [round(x, 4), round(y, 4), round(yaw, 5)], "pose_mode": mode,
            "camera": cam.as_dict(), "lighting": lighting, "sensor": sensor, "augment": augment,
            "objects": [{k2: v for k2, v in ob.items() if k2 != "pixels"} | {"pixels": ob["pixels"]} for ob in objects],
        }
        return Frame(rgb, labels, record)

    def frames(self, count: int) -> Iterator[Frame]:
        for _ in range(count):
            yield self.render()


__all__ = [
    "OBSTACLE_CLASSES", "WALL_THICKNESS_M", "Camera", "EpisodeRenderer", "Frame", "augment_frame", "episode_rng",
    "frame_objects", "nominal_camera", "ray_footprint_point", "room_kinds", "sample_pose", "sensor_effects",
    "variant_spec",
]
