"""World files: the rooms, doors, tape path, obstacles, lighting and start/goal of a simulation.

A world is a TOML file (``docs/worlds.md`` documents every key) loaded with :mod:`tomllib`
into frozen dataclasses. Loading validates everything a world author can get wrong and
raises :class:`WorldError`, whose one-line message names the file, the dotted key (e.g.
``obstacles[2].radius_m``), the bad value and what is allowed, with a "did you mean" hint
for misspelt keys and world names.

Everything here is pure geometry and bookkeeping: no MuJoCo. The MJCF builder
(:mod:`drivers.sim.mjcf`) turns a :class:`WorldSpec` into a model; the firmware can read the
same spec as its map.

Conventions: metres, seconds, degrees in the file (``yaw_deg``) and radians in code that
says so (``yaw_rad``); x east, y north, yaw counter-clockwise from +x.
"""

from __future__ import annotations

import bisect
import difflib
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: folder of the bundled worlds (``load_world("office")``)
WORLDS_DIR = Path(__file__).with_name("worlds")

#: thickness of every wall; walls are centred on the room boundary, so each room loses
#: half of it along each side
WALL_THICKNESS_M = 0.10
#: a static obstacle must stay clear of a disc of this radius around the start position
#: (the default robot body's plan-view radius is 0.114 m)
START_CLEARANCE_M = 0.15
#: two footprints closer than this into each other count as overlapping (touching is fine)
OVERLAP_TOLERANCE_M = 1e-3
#: how far a door's ``at`` may lie off the wall line
DOOR_SNAP_M = 0.02
#: nominal light level before the first ``[[lighting]]`` change
NOMINAL_LIGHT_LEVEL = 1.0

Point = tuple[float, float]
Colour = tuple[float, float, float]


# ---------------------------------------------------------------------------------------
# errors


class WorldError(ValueError):
    """A world file is malformed; ``file``, ``key``, ``value`` and ``allowed`` say how.

    The message is one line: ``<file>: `<key>` must be <allowed>; got <value>`` (or "unknown
    key ..." / "missing key ..."), followed by ``; did you mean '...'?`` when a close match
    exists.
    """

    def __init__(
        self,
        file: str,
        key: str,
        value: object,
        allowed: str,
        *,
        hint: str | None = None,
        problem: str = "bad",
    ) -> None:
        self.file = file
        self.key = key
        self.value = value
        self.allowed = allowed
        self.hint = hint
        if problem == "unknown":
            message = f"{file}: unknown key `{key}` (allowed here: {allowed}); got {key.rsplit('.', 1)[-1]} = {value!r}"
        elif problem == "missing":
            message = f"{file}: missing key `{key}`, which must be {allowed}"
        else:
            message = f"{file}: `{key}` must be {allowed}; got {value!r}"
        if hint is not None:
            message += f"; did you mean {hint!r}?"
        super().__init__(message)


class WorldNotFound(WorldError, FileNotFoundError):
    """``load_world`` was given a name that is not bundled or a path that does not exist."""


def _close_match(word: str, choices: Iterable[str]) -> str | None:
    """The closest of ``choices`` to ``word`` (ignoring case), if any is close (difflib)."""
    by_lower = {c.lower(): c for c in sorted(choices)}
    matches = difflib.get_close_matches(word.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[matches[0]] if matches else None


# ---------------------------------------------------------------------------------------
# texture presets


@dataclass(frozen=True, slots=True)
class TexturePreset:
    """A MuJoCo builtin procedural texture (``<texture builtin=...>``) with its colours.

    ``repeat_m`` is the side of one texture tile in metres (``texuniform`` repeat = 1 /
    ``repeat_m``); a checker texture holds 2 x 2 cells per tile.
    """

    builtin: str
    rgb1: Colour
    rgb2: Colour
    mark: str = "none"
    markrgb: Colour = (0.0, 0.0, 0.0)
    random: float = 0.0
    repeat_m: tuple[float, float] = (1.0, 1.0)
    description: str = ""


#: named presets for ``wall_texture`` and ``floor_texture`` (any preset works for either)
TEXTURES: dict[str, TexturePreset] = {
    "plaster": TexturePreset(
        "flat", (0.86, 0.85, 0.81), (0.86, 0.85, 0.81), "random", (0.74, 0.73, 0.70), 0.08,
        (0.5, 0.5), "off-white speckled plaster"),
    "paint_blue": TexturePreset(
        "flat", (0.50, 0.64, 0.84), (0.50, 0.64, 0.84), "random", (0.44, 0.57, 0.76), 0.05,
        (0.5, 0.5), "pale blue paint"),
    "paint_green": TexturePreset(
        "flat", (0.58, 0.76, 0.56), (0.58, 0.76, 0.56), "random", (0.50, 0.68, 0.49), 0.05,
        (0.5, 0.5), "pale green paint"),
    "paint_yellow": TexturePreset(
        "flat", (0.90, 0.83, 0.52), (0.90, 0.83, 0.52), "random", (0.82, 0.75, 0.45), 0.05,
        (0.5, 0.5), "warm yellow paint"),
    "brick": TexturePreset(
        "checker", (0.62, 0.30, 0.22), (0.56, 0.27, 0.20), "edge", (0.80, 0.78, 0.72), 0.0,
        (0.5, 0.16), "red brick, 0.25 x 0.08 m with light mortar"),
    "wood": TexturePreset(
        "checker", (0.56, 0.39, 0.23), (0.50, 0.34, 0.20), "edge", (0.33, 0.22, 0.12), 0.0,
        (2.0, 0.3), "wooden planks, 1.0 x 0.15 m"),
    "carpet": TexturePreset(
        "flat", (0.42, 0.40, 0.46), (0.42, 0.40, 0.46), "random", (0.33, 0.31, 0.37), 0.35,
        (0.25, 0.25), "grey-violet needle-felt carpet"),
    "tiles": TexturePreset(
        "checker", (0.84, 0.84, 0.81), (0.79, 0.79, 0.77), "edge", (0.55, 0.55, 0.53), 0.0,
        (0.6, 0.6), "light ceramic tiles, 0.3 m, grey grout"),
    "concrete": TexturePreset(
        "flat", (0.62, 0.61, 0.58), (0.62, 0.61, 0.58), "random", (0.52, 0.51, 0.49), 0.25,
        (0.5, 0.5), "grey concrete"),
    "linoleum": TexturePreset(
        "flat", (0.66, 0.74, 0.66), (0.66, 0.74, 0.66), "random", (0.60, 0.68, 0.60), 0.04,
        (0.5, 0.5), "pale green linoleum"),
    "checker": TexturePreset(
        "checker", (0.85, 0.85, 0.85), (0.25, 0.25, 0.25), "none", (0.0, 0.0, 0.0), 0.0,
        (1.0, 1.0), "high-contrast 0.5 m checkerboard"),
    # presets of the room kinds' palettes (ROOM_KIND_PALETTES)
    "paint_grey": TexturePreset(
        "flat", (0.70, 0.71, 0.72), (0.70, 0.71, 0.72), "random", (0.62, 0.63, 0.64), 0.05,
        (0.5, 0.5), "light grey paint"),
    "paint_white": TexturePreset(
        "flat", (0.93, 0.93, 0.92), (0.93, 0.93, 0.92), "random", (0.85, 0.85, 0.84), 0.03,
        (0.5, 0.5), "white gloss paint"),
    "stone": TexturePreset(
        "checker", (0.78, 0.74, 0.66), (0.72, 0.68, 0.60), "edge", (0.60, 0.57, 0.50), 0.0,
        (1.2, 0.8), "sandstone cladding, 0.6 x 0.4 m slabs"),
    "wall_tiles": TexturePreset(
        "checker", (0.92, 0.94, 0.95), (0.88, 0.90, 0.92), "edge", (0.62, 0.66, 0.70), 0.0,
        (0.3, 0.3), "white wall tiles, 0.15 m, grey grout"),
    "block": TexturePreset(
        "checker", (0.58, 0.58, 0.56), (0.54, 0.54, 0.52), "edge", (0.40, 0.40, 0.39), 0.0,
        (0.8, 0.4), "grey concrete blocks, 0.4 x 0.2 m"),
    "linoleum_grey": TexturePreset(
        "flat", (0.60, 0.60, 0.58), (0.60, 0.60, 0.58), "random", (0.52, 0.52, 0.51), 0.06,
        (0.5, 0.5), "speckled grey linoleum"),
    "linoleum_blue": TexturePreset(
        "flat", (0.52, 0.58, 0.68), (0.52, 0.58, 0.68), "random", (0.46, 0.51, 0.60), 0.06,
        (0.5, 0.5), "speckled blue-grey linoleum"),
    "carpet_blue": TexturePreset(
        "flat", (0.24, 0.30, 0.44), (0.24, 0.30, 0.44), "random", (0.18, 0.23, 0.35), 0.35,
        (0.25, 0.25), "dark blue needle-felt carpet"),
    "carpet_tiles": TexturePreset(
        "checker", (0.40, 0.36, 0.32), (0.34, 0.31, 0.28), "random", (0.30, 0.27, 0.24), 0.2,
        (1.0, 1.0), "brown carpet tiles, 0.5 m, laid in alternating directions"),
    "marble": TexturePreset(
        "checker", (0.90, 0.88, 0.84), (0.70, 0.66, 0.60), "random", (0.80, 0.78, 0.74), 0.1,
        (1.6, 1.6), "cream and beige marble slabs, 0.8 m"),
    "tiles_dark": TexturePreset(
        "checker", (0.36, 0.36, 0.38), (0.30, 0.30, 0.32), "edge", (0.20, 0.20, 0.21), 0.0,
        (1.2, 1.2), "dark stone tiles, 0.6 m"),
    "epoxy": TexturePreset(
        "flat", (0.56, 0.64, 0.60), (0.56, 0.64, 0.60), "random", (0.62, 0.70, 0.66), 0.02,
        (0.5, 0.5), "sealed grey-green epoxy floor"),
    "epoxy_white": TexturePreset(
        "flat", (0.84, 0.85, 0.86), (0.84, 0.85, 0.86), "random", (0.76, 0.77, 0.78), 0.02,
        (0.5, 0.5), "sealed white epoxy floor"),
    "planks_rough": TexturePreset(
        "checker", (0.46, 0.36, 0.25), (0.40, 0.31, 0.22), "edge", (0.25, 0.19, 0.13), 0.0,
        (2.4, 0.5), "worn wide floor planks, 1.2 x 0.25 m"),
    "asphalt": TexturePreset(
        "flat", (0.36, 0.35, 0.34), (0.36, 0.35, 0.34), "random", (0.46, 0.45, 0.43), 0.3,
        (0.25, 0.25), "dark sealed warehouse concrete"),
}

#: the kinds of room (``[[rooms]] kind``): the place classes of the learned room classifier.
#: A kind stands for a consistent look shared across worlds (its palette below) and a layout
#: (corridors are narrow, halls large).
ROOM_KINDS: tuple[str, ...] = ("corridor", "office", "hall", "lab", "storage")


@dataclass(frozen=True, slots=True)
class KindPalette:
    """What rooms of one kind look like: the presets their walls and floors are drawn from
    when a dataset randomises the world (``robot dataset``), and their usual wall height."""

    walls: tuple[str, ...]
    floors: tuple[str, ...]
    wall_height_m: tuple[float, float]


#: the floor presets of different kinds do not overlap (the camera, 12 cm up and pitched down,
#: sees mostly floor); wall presets may be shared
ROOM_KIND_PALETTES: dict[str, KindPalette] = {
    "corridor": KindPalette(("plaster", "paint_grey", "paint_green", "brick"),
                            ("linoleum", "linoleum_grey", "linoleum_blue"), (1.8, 2.4)),
    "office": KindPalette(("paint_blue", "paint_yellow", "paint_green", "plaster"),
                          ("carpet", "carpet_blue", "carpet_tiles", "wood"), (1.4, 2.0)),
    "hall": KindPalette(("plaster", "stone", "paint_white"),
                        ("tiles", "marble", "tiles_dark"), (2.0, 3.0)),
    "lab": KindPalette(("paint_white", "wall_tiles", "plaster"),
                       ("epoxy", "epoxy_white", "concrete"), (1.6, 2.2)),
    "storage": KindPalette(("brick", "block", "paint_grey"),
                           ("planks_rough", "asphalt"), (1.8, 2.6)),
}

#: colour of an obstacle whose table gives none, by class
DEFAULT_OBSTACLE_COLOURS: dict[str, Colour] = {
    "box": (0.66, 0.50, 0.32),
    "bin": (0.30, 0.33, 0.36),
    "chair": (0.55, 0.16, 0.14),
    "person": (0.36, 0.44, 0.30),
}
_FALLBACK_OBSTACLE_COLOUR: Colour = (0.5, 0.5, 0.5)


# ---------------------------------------------------------------------------------------
# the spec


@dataclass(frozen=True, slots=True)
class Room:
    """An axis-aligned rectangular room; ``footprint`` is (x0, y0, x1, y1) in metres."""

    name: str
    footprint: tuple[float, float, float, float]
    wall_height_m: float = 1.5
    wall_texture: str = "plaster"
    floor_texture: str = "concrete"
    #: the kind of room (:data:`ROOM_KINDS`), the place class a dataset labels it with;
    #: ``None`` when the world file gives none (such rooms cannot go into a dataset)
    kind: str | None = None

    def contains(self, x: float, y: float, margin_m: float = 0.0) -> bool:
        """True if (x, y) lies inside the footprint shrunk by ``margin_m`` (boundary included)."""
        x0, y0, x1, y1 = self.footprint
        return x0 + margin_m <= x <= x1 - margin_m and y0 + margin_m <= y <= y1 - margin_m

    @property
    def centre(self) -> Point:
        x0, y0, x1, y1 = self.footprint
        return (x0 + x1) / 2, (y0 + y1) / 2

    @property
    def size_m(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.footprint
        return x1 - x0, y1 - y0


@dataclass(frozen=True, slots=True)
class Door:
    """A gap of ``width_m`` centred on ``at`` in the wall the two rooms of ``between`` share."""

    between: tuple[str, str]
    at: Point
    width_m: float = 0.9


@dataclass(frozen=True, slots=True)
class TapePath:
    """The floor tape the robot follows: a polyline of ``points``, ``width_m`` wide."""

    points: tuple[Point, ...]
    width_m: float = 0.05
    colour: Colour = (0.10, 0.35, 0.90)

    @property
    def length_m(self) -> float:
        return sum(math.dist(a, b) for a, b in zip(self.points, self.points[1:], strict=False))


#: how long a yielding walker holds still before it walks round the robot (`patience_s`)
DEFAULT_PATIENCE_S = 3.0


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A box or a cylinder standing on the floor, static or moving along ``waypoints``.

    A moving obstacle starts at ``at``, waits ``start_s``, then walks the route
    ``[at, *waypoints]`` at ``speed_m_s``, pausing ``pause_s`` at every vertex it reaches;
    ``mode="loop"`` closes the route back to ``at``, ``"pingpong"`` walks it back and forth.
    Its yaw stays ``yaw_deg``. With ``yield_m > 0`` it holds still whenever walking on would
    bring its edge closer than ``yield_m`` to the robot's, and resumes its schedule from there;
    after holding still ``patience_s`` it walks round the robot instead, ``yield_m`` off it.
    """

    name: str
    cls: str
    shape: str
    at: Point
    yaw_deg: float = 0.0
    colour: Colour = _FALLBACK_OBSTACLE_COLOUR
    #: full extents (sx, sy, sz) of a box
    size_m: tuple[float, float, float] | None = None
    radius_m: float | None = None
    #: height of a cylinder; for a box it is filled in from ``size_m[2]``
    height_m: float | None = None
    waypoints: tuple[Point, ...] = ()
    speed_m_s: float | None = None
    mode: str = "loop"
    pause_s: float = 0.0
    start_s: float = 0.0
    #: a walker that would come closer than this to the robot holds still instead (people
    #: do not walk into a robot they can see); 0 walks blindly
    yield_m: float = 0.0
    #: a yielding walker held still this long walks round the robot (a person does not wait
    #: for ever for a robot that waits for them); 0 waits for ever
    patience_s: float = DEFAULT_PATIENCE_S
    _legs: tuple[tuple[float, float, Point, Point], ...] = field(
        default=(), init=False, repr=False, compare=False)
    _leg_starts: tuple[float, ...] = field(default=(), init=False, repr=False, compare=False)
    _cycle_s: float = field(default=0.0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.shape not in ("box", "cylinder"):
            raise ValueError(f"Obstacle.shape must be 'box' or 'cylinder'; got {self.shape!r}")
        if self.shape == "box":
            if self.size_m is None or len(self.size_m) != 3:
                raise ValueError(f"a box Obstacle needs size_m = (sx, sy, sz); got {self.size_m!r}")
            object.__setattr__(self, "height_m", self.size_m[2])
        elif self.radius_m is None or self.height_m is None:
            raise ValueError(
                f"a cylinder Obstacle needs radius_m and height_m; got {self.radius_m!r}, {self.height_m!r}")
        if self.mode not in ("loop", "pingpong"):
            raise ValueError(f"Obstacle.mode must be 'loop' or 'pingpong'; got {self.mode!r}")
        if self.waypoints:
            if self.speed_m_s is None or not self.speed_m_s > 0:
                raise ValueError(f"a moving Obstacle needs speed_m_s > 0; got {self.speed_m_s!r}")
            legs, cycle_s = _route_legs(self.route, self.mode, self.speed_m_s, self.pause_s)
            object.__setattr__(self, "_legs", legs)
            object.__setattr__(self, "_leg_starts", tuple(leg[0] for leg in legs))
            object.__setattr__(self, "_cycle_s", cycle_s)

    @property
    def moving(self) -> bool:
        return bool(self.waypoints)

    @property
    def route(self) -> tuple[Point, ...]:
        """The vertices a moving obstacle walks: ``at`` then ``waypoints``."""
        return (self.at, *self.waypoints)

    @property
    def dims(self) -> tuple[float, ...]:
        """(sx, sy, sz) full extents of a box, (radius, height) of a cylinder."""
        if self.shape == "box":
            assert self.size_m is not None
            return self.size_m
        assert self.radius_m is not None and self.height_m is not None
        return (self.radius_m, self.height_m)

    @property
    def plan_radius_m(self) -> float:
        """Radius of the circle that bounds the footprint."""
        if self.shape == "box":
            assert self.size_m is not None
            return math.hypot(self.size_m[0], self.size_m[1]) / 2
        assert self.radius_m is not None
        return self.radius_m

    def position_at(self, t_s: float) -> Point:
        """Centre (x, y) at sim time ``t_s``: piecewise-linear along the route, by the schedule."""
        if not self._legs or t_s <= self.start_s:
            return self.at
        if self._cycle_s <= 0.0:
            return self.at
        tau = (t_s - self.start_s) % self._cycle_s
        i = bisect.bisect_right(self._leg_starts, tau) - 1
        t0, t1, a, b = self._legs[max(i, 0)]
        if t1 <= t0:
            return b
        f = min(max((tau - t0) / (t1 - t0), 0.0), 1.0)
        return a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])


def _route_legs(
    route: Sequence[Point], mode: str, speed_m_s: float, pause_s: float
) -> tuple[tuple[tuple[float, float, Point, Point], ...], float]:
    """The timed legs of one cycle of a route: (t_start, t_end, from, to); pauses are legs
    from a point to itself."""
    if mode == "loop":
        vertices = [*route, route[0]]
    else:  # pingpong
        vertices = [*route, *reversed(route[:-1])]
    legs: list[tuple[float, float, Point, Point]] = []
    t = 0.0
    for a, b in zip(vertices, vertices[1:], strict=False):
        dt = math.dist(a, b) / speed_m_s
        legs.append((t, t + dt, a, b))
        t += dt
        if pause_s > 0:
            legs.append((t, t + pause_s, b, b))
            t += pause_s
    return tuple(legs), t


@dataclass(frozen=True, slots=True)
class LightChange:
    """From ``at_s`` the light level ramps linearly over ``ramp_s`` to ``level`` (x nominal)."""

    at_s: float
    level: float
    ramp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class StartPose:
    at: Point
    yaw_deg: float = 0.0

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@dataclass(frozen=True, slots=True)
class Goal:
    at: Point
    radius_m: float = 0.3
    name: str = "goal"


@dataclass(frozen=True, slots=True)
class Wall:
    """One straight piece of wall, ``WALL_THICKNESS_M`` thick, centred on a room boundary.

    ``axis`` is the direction it runs: ``"x"`` for a wall along y = ``c`` from x = ``lo``
    to ``hi``, ``"y"`` for a wall along x = ``c``. ``rooms`` names the room on the low side
    (y < c or x < c) and on the high side, ``None`` where there is no room (outer wall).
    """

    axis: str
    c: float
    lo: float
    hi: float
    height_m: float
    rooms: tuple[str | None, str | None]

    @property
    def rect(self) -> tuple[float, float, float, float]:
        """(cx, cy, half_x, half_y) of the full-thickness wall in plan view."""
        half_t = WALL_THICKNESS_M / 2
        mid, half = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        if self.axis == "x":
            return mid, self.c, half, half_t
        return self.c, mid, half_t, half

    @property
    def length_m(self) -> float:
        return self.hi - self.lo


@dataclass(frozen=True, slots=True)
class WorldSpec:
    """A validated world. Build one with :func:`load_world` or :func:`parse_world`."""

    name: str
    rooms: tuple[Room, ...]
    path: TapePath
    start: StartPose
    goal: Goal
    doors: tuple[Door, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    lighting: tuple[LightChange, ...] = ()
    description: str = ""
    file: str = "<memory>"
    #: texture presets of this world beyond :data:`TEXTURES` (name, preset), looked up first
    #: by the MJCF builder; a dataset's randomised variants of a world put their recoloured
    #: presets here. World files cannot set it.
    extra_textures: tuple[tuple[str, TexturePreset], ...] = ()
    walls: tuple[Wall, ...] = field(default=(), init=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "walls", build_walls(self.rooms, self.doors))

    def texture(self, name: str) -> TexturePreset:
        """The preset called ``name``: this world's :attr:`extra_textures` first, then :data:`TEXTURES`."""
        for extra, preset in self.extra_textures:
            if extra == name:
                return preset
        return TEXTURES[name]

    def room_at(self, x: float, y: float) -> str | None:
        """Name of the room containing (x, y) (the first in file order on a shared wall)."""
        for room in self.rooms:
            if room.contains(x, y):
                return room.name
        return None

    def room(self, name: str) -> Room:
        for room in self.rooms:
            if room.name == name:
                return room
        raise KeyError(f"no room named {name!r} in world {self.name!r}; rooms: {[r.name for r in self.rooms]}")

    @property
    def path_length_m(self) -> float:
        """Length of the tape polyline."""
        return self.path.length_m

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of all rooms together."""
        return (
            min(r.footprint[0] for r in self.rooms),
            min(r.footprint[1] for r in self.rooms),
            max(r.footprint[2] for r in self.rooms),
            max(r.footprint[3] for r in self.rooms),
        )

    @property
    def moving_obstacles(self) -> tuple[Obstacle, ...]:
        return tuple(o for o in self.obstacles if o.moving)

    def light_level(self, t_s: float) -> float:
        """Light level (multiplier of nominal) at ``t_s``: piecewise linear, see :class:`LightChange`."""
        return light_level(self.lighting, t_s)


def light_level(changes: Sequence[LightChange], t_s: float) -> float:
    """The level at ``t_s`` of a schedule of changes sorted by ``at_s`` (starting at nominal)."""
    level = NOMINAL_LIGHT_LEVEL
    for change in changes:
        if t_s < change.at_s:
            break
        if change.ramp_s > 0 and t_s < change.at_s + change.ramp_s:
            f = (t_s - change.at_s) / change.ramp_s
            return level + f * (change.level - level)
        level = change.level
    return level


# ---------------------------------------------------------------------------------------
# plan-view geometry (pure functions)


def distance_to_polyline(x: float, y: float, points: Sequence[Sequence[float]]) -> float:
    """Euclidean distance from (x, y) to the nearest point of the polyline through ``points``."""
    if len(points) == 0:
        raise ValueError(f"`points` must hold at least one point; got {list(points)!r}")
    if len(points) == 1:
        return math.dist((x, y), (points[0][0], points[0][1]))
    return min(
        point_segment_distance((x, y), (a[0], a[1]), (b[0], b[1]))
        for a, b in zip(points, points[1:], strict=False)
    )


def point_segment_distance(p: Point, a: Point, b: Point) -> float:
    """Distance from point ``p`` to the segment ``a``-``b``."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    length2 = dx * dx + dy * dy
    if length2 == 0.0:
        return math.dist(p, a)
    f = min(max(((p[0] - ax) * dx + (p[1] - ay) * dy) / length2, 0.0), 1.0)
    return math.dist(p, (ax + f * dx, ay + f * dy))


def _cross(o: Point, a: Point, b: Point) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def segments_intersect(a: Point, b: Point, c: Point, d: Point) -> bool:
    """True if segment a-b and segment c-d share a point."""
    d1, d2 = _cross(c, d, a), _cross(c, d, b)
    d3, d4 = _cross(a, b, c), _cross(a, b, d)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True

    def on(p: Point, q: Point, r: Point) -> bool:  # r on segment p-q, given collinear
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(p[1], q[1])

    return (
        (d1 == 0 and on(c, d, a)) or (d2 == 0 and on(c, d, b))
        or (d3 == 0 and on(a, b, c)) or (d4 == 0 and on(a, b, d))
    )


def segment_distance(a: Point, b: Point, c: Point, d: Point) -> float:
    """Distance between segment a-b and segment c-d (0 if they cross)."""
    if segments_intersect(a, b, c, d):
        return 0.0
    return min(
        point_segment_distance(a, c, d), point_segment_distance(b, c, d),
        point_segment_distance(c, a, b), point_segment_distance(d, a, b),
    )


@dataclass(frozen=True, slots=True)
class Shape2D:
    """A plan-view convex shape: the Minkowski sum of a convex polygon (a point, a segment
    or a polygon listed counter-clockwise) and a disc of ``radius_m``."""

    points: tuple[Point, ...]
    radius_m: float = 0.0


def rect_shape(cx: float, cy: float, half_x: float, half_y: float, yaw_rad: float = 0.0) -> Shape2D:
    """A rectangle centred on (cx, cy) with half extents along its own axes, rotated by yaw."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    corners = ((half_x, half_y), (-half_x, half_y), (-half_x, -half_y), (half_x, -half_y))
    return Shape2D(tuple((cx + c * u - s * v, cy + s * u + c * v) for u, v in corners))


def _inside_convex(p: Point, polygon: Sequence[Point]) -> bool:
    if len(polygon) < 3:
        return False
    signs = [_cross(polygon[i], polygon[(i + 1) % len(polygon)], p) for i in range(len(polygon))]
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


def _edges(points: Sequence[Point]) -> list[tuple[Point, Point]]:
    if len(points) == 1:
        return [(points[0], points[0])]
    if len(points) == 2:
        return [(points[0], points[1])]
    return [(points[i], points[(i + 1) % len(points)]) for i in range(len(points))]


def shape_distance(a: Shape2D, b: Shape2D) -> float:
    """Signed-ish gap between two shapes: the polygon distance minus both radii.

    Positive is clearance; zero or negative means they touch or overlap (the depth is exact
    only for discs and capsules, polygons that intersect report minus their radii).
    """
    if any(_inside_convex(p, a.points) for p in b.points) or any(
        _inside_convex(p, b.points) for p in a.points
    ):
        gap = 0.0
    else:
        gap = min(segment_distance(p, q, r, s) for p, q in _edges(a.points) for r, s in _edges(b.points))
    return gap - a.radius_m - b.radius_m


def obstacle_shape(obstacle: Obstacle, at: Point | None = None, shrink_m: float = 0.0) -> Shape2D:
    """Plan-view footprint of ``obstacle`` centred at ``at`` (default its ``at``)."""
    x, y = obstacle.at if at is None else at
    if obstacle.shape == "box":
        assert obstacle.size_m is not None
        sx, sy, _ = obstacle.size_m
        return rect_shape(x, y, sx / 2 - shrink_m, sy / 2 - shrink_m, math.radians(obstacle.yaw_deg))
    assert obstacle.radius_m is not None
    return Shape2D(((x, y),), obstacle.radius_m - shrink_m)


def wall_shape(wall: Wall, shrink_m: float = 0.0) -> Shape2D:
    cx, cy, hx, hy = wall.rect
    return rect_shape(cx, cy, hx - shrink_m, hy - shrink_m)


# ---------------------------------------------------------------------------------------
# walls from rooms and doors


def _edge_lines(rooms: Sequence[Room]) -> dict[tuple[str, float], list[tuple[float, float, int, str]]]:
    """Room edges grouped by line: (axis, c) -> [(lo, hi, side, room)], side +1 if the room
    lies on the high side of the line."""
    lines: dict[tuple[str, float], list[tuple[float, float, int, str]]] = {}
    for room in rooms:
        x0, y0, x1, y1 = room.footprint
        for axis, c, lo, hi, side in (
            ("x", y0, x0, x1, +1), ("x", y1, x0, x1, -1),
            ("y", x0, y0, y1, +1), ("y", x1, y0, y1, -1),
        ):
            lines.setdefault((axis, round(c, 6)), []).append((lo, hi, side, room.name))
    return lines


def _door_line(door: Door, rooms_by_name: Mapping[str, Room]) -> tuple[str, float, float, float] | None:
    """(axis, c, lo, hi) of the wall ``door``'s rooms share, or None if they share none."""
    a, b = rooms_by_name[door.between[0]], rooms_by_name[door.between[1]]
    ax0, ay0, ax1, ay1 = a.footprint
    bx0, by0, bx1, by1 = b.footprint
    for ca, cb, axis, lo, hi in (
        (ax1, bx0, "y", max(ay0, by0), min(ay1, by1)),
        (ax0, bx1, "y", max(ay0, by0), min(ay1, by1)),
        (ay1, by0, "x", max(ax0, bx0), min(ax1, bx1)),
        (ay0, by1, "x", max(ax0, bx0), min(ax1, bx1)),
    ):
        if abs(ca - cb) < 1e-6 and hi - lo > 1e-6:
            return axis, ca, lo, hi
    return None


def build_walls(rooms: Sequence[Room], doors: Sequence[Door]) -> tuple[Wall, ...]:
    """The wall pieces of the rooms, each shared wall once, with the doors cut out.

    Along every boundary line the room edges are swept: each stretch with the same rooms on
    either side becomes one piece, door gaps are removed, and the ends of a line's solid
    run are extended by half a wall thickness so corners close.
    """
    rooms_by_name = {r.name: r for r in rooms}
    heights = {r.name: r.wall_height_m for r in rooms}
    gaps: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for door in doors:
        if door.between[0] not in rooms_by_name or door.between[1] not in rooms_by_name:
            continue
        line = _door_line(door, rooms_by_name)
        if line is None:
            continue
        axis, c, _, _ = line
        centre = door.at[0] if axis == "x" else door.at[1]
        gaps.setdefault((axis, round(c, 6)), []).append(
            (centre - door.width_m / 2, centre + door.width_m / 2))

    walls: list[Wall] = []
    half_t = WALL_THICKNESS_M / 2
    for (axis, c), edges in sorted(_edge_lines(rooms).items()):
        line_gaps = gaps.get((axis, c), [])
        cuts = sorted({v for lo, hi, _, _ in edges for v in (lo, hi)} | {v for g in line_gaps for v in g})
        # elementary stretches with their state: (low-side room, high-side room) or None
        pieces: list[tuple[float, float, tuple[str | None, str | None] | None]] = []
        for lo, hi in zip(cuts, cuts[1:], strict=False):
            mid = (lo + hi) / 2
            low = next((r for a, b, s, r in edges if s == -1 and a <= mid <= b), None)
            high = next((r for a, b, s, r in edges if s == +1 and a <= mid <= b), None)
            in_gap = any(g0 <= mid <= g1 for g0, g1 in line_gaps)
            state = None if (low is None and high is None) else ("gap" if in_gap else (low, high))
            if pieces and pieces[-1][2] == state:
                pieces[-1] = (pieces[-1][0], hi, state)
            else:
                pieces.append((lo, hi, state))
        for i, (lo, hi, state) in enumerate(pieces):
            if state is None or state == "gap":
                continue
            before = pieces[i - 1][2] if i > 0 else None
            after = pieces[i + 1][2] if i + 1 < len(pieces) else None
            lo_ext = lo - half_t if before is None else lo
            hi_ext = hi + half_t if after is None else hi
            height = max(heights[r] for r in state if r is not None)
            walls.append(Wall(axis, float(c), lo_ext, hi_ext, height, state))  # type: ignore[arg-type]
    return tuple(walls)


# ---------------------------------------------------------------------------------------
# parsing and validation

_MISSING = object()


class _Table:
    """Reads one TOML table: rejects unknown keys, checks types and ranges, names keys."""

    def __init__(self, file: str, data: object, prefix: str, keys: Iterable[str]) -> None:
        self.file = file
        self.prefix = prefix
        self.keys = sorted(keys)
        if not isinstance(data, Mapping):
            raise WorldError(file, prefix or "<top level>", data, "a table")
        self.data = data
        for key, value in data.items():
            if key not in self.keys:
                raise WorldError(
                    file, self.name(key), value, ", ".join(repr(k) for k in self.keys),
                    hint=_close_match(key, self.keys), problem="unknown")

    def name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def fail(self, key: str, value: object, allowed: str, hint: str | None = None) -> WorldError:
        return WorldError(self.file, self.name(key), value, allowed, hint=hint)

    def raw(self, key: str, default: object, allowed: str) -> object:
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise WorldError(self.file, self.name(key), None, allowed, problem="missing")
        return default

    def string(
        self, key: str, default: object = _MISSING, choices: Iterable[str] | None = None,
        *, allow_empty: bool = False,
    ) -> str:
        allowed = "a string" if allow_empty else "a non-empty string"
        if choices is not None:
            choices = sorted(choices)
            allowed = "one of " + ", ".join(repr(c) for c in choices)
        value = self.raw(key, default, allowed)
        if not isinstance(value, str) or (not value.strip() and not allow_empty):
            raise self.fail(key, value, allowed)
        if choices is not None and value not in choices:
            raise self.fail(key, value, allowed, hint=_close_match(value, choices))
        return value

    def number(
        self, key: str, lo: float, hi: float, default: object = _MISSING, *, lo_open: bool = False,
    ) -> float:
        allowed = _range_text(lo, hi, lo_open)
        return self.check_number(key, self.raw(key, default, allowed), lo, hi, lo_open)

    def check_number(self, key: str, value: object, lo: float, hi: float, lo_open: bool = False) -> float:
        """``value`` as a float if it is a finite number (not a bool) in the range, else raise."""
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            v = float(value)  # type: ignore[arg-type]
            ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
        if not ok:
            raise self.fail(key, value, _range_text(lo, hi, lo_open))
        return float(value)  # type: ignore[arg-type]

    def numbers(
        self, key: str, count: int, lo: float, hi: float, default: object = _MISSING,
        *, lo_open: bool = False, what: str = "numbers",
    ) -> tuple[float, ...]:
        allowed = f"a list of {count} {what}"
        value = self.raw(key, default, allowed)
        if not isinstance(value, list | tuple) or len(value) != count:
            raise self.fail(key, value, allowed)
        return tuple(self.check_number(f"{key}[{i}]", v, lo, hi, lo_open) for i, v in enumerate(value))

    def point(self, key: str, default: object = _MISSING) -> Point:
        x, y = self.numbers(key, 2, -1000.0, 1000.0, default, what="coordinates [x, y] in metres")
        return x, y

    def points(self, key: str, min_count: int, default: object = _MISSING) -> tuple[Point, ...]:
        allowed = f"a list of at least {min_count} points [x, y] in metres"
        value = self.raw(key, default, allowed)
        if not isinstance(value, list | tuple) or len(value) < min_count:
            raise self.fail(key, value, allowed)
        out: list[Point] = []
        for i, p in enumerate(value):
            if not isinstance(p, list | tuple) or len(p) != 2:
                raise self.fail(f"{key}[{i}]", p, "a point [x, y] in metres")
            out.append((
                self.check_number(f"{key}[{i}][0]", p[0], -1000.0, 1000.0),
                self.check_number(f"{key}[{i}][1]", p[1], -1000.0, 1000.0),
            ))
        return tuple(out)

    def colour(self, key: str, default: Colour) -> Colour:
        r, g, b = self.numbers(key, 3, 0.0, 1.0, default, what="colour components [r, g, b] in [0, 1]")
        return r, g, b

    def tables(self, key: str, required: bool) -> list[object]:
        allowed = f"an array of tables [[{self.name(key)}]]" + (" with at least one entry" if required else "")
        value = self.raw(key, _MISSING if required else [], allowed)
        if not isinstance(value, list) or (required and not value):
            raise self.fail(key, value, allowed)
        return value


def _range_text(lo: float, hi: float, lo_open: bool) -> str:
    return f"a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


_TOP_KEYS = ("name", "description", "rooms", "doors", "path", "obstacles", "lighting", "start", "goal")
_ROOM_KEYS = ("name", "footprint", "wall_height_m", "wall_texture", "floor_texture", "kind")
_DOOR_KEYS = ("between", "at", "width_m")
_PATH_KEYS = ("points", "width_m", "colour")
_OBSTACLE_COMMON = ("name", "class", "shape", "at", "yaw_deg", "colour",
                    "waypoints", "speed_m_s", "mode", "pause_s", "start_s", "yield_m", "patience_s")
_OBSTACLE_KEYS = {
    "box": (*_OBSTACLE_COMMON, "size_m"),
    "cylinder": (*_OBSTACLE_COMMON, "radius_m", "height_m"),
}
_MOVING_KEYS = ("speed_m_s", "mode", "pause_s", "start_s", "yield_m", "patience_s")
_LIGHT_KEYS = ("at_s", "level", "ramp_s")
_START_KEYS = ("at", "yaw_deg")
_GOAL_KEYS = ("name", "at", "radius_m")


def parse_world(data: Mapping[str, Any], file: str = "<memory>") -> WorldSpec:
    """Validate the parsed TOML ``data`` of a world and build its :class:`WorldSpec`.

    Raises :class:`WorldError` for the first problem found (structure first, then the
    geometry: rooms, doors, path, obstacles, start and goal).
    """
    top = _Table(file, data, "", _TOP_KEYS)
    name = top.string("name")
    description = top.string("description", "", allow_empty=True)

    rooms: list[Room] = []
    for i, raw in enumerate(top.tables("rooms", required=True)):
        t = _Table(file, raw, f"rooms[{i}]", _ROOM_KEYS)
        room_name = t.string("name")
        if any(r.name == room_name for r in rooms):
            raise t.fail("name", room_name, "unique among the rooms")
        fp = t.numbers("footprint", 4, -1000.0, 1000.0, what="numbers [x0, y0, x1, y1] in metres")
        x0, y0, x1, y1 = fp
        if not (x1 - x0 >= 0.5 and y1 - y0 >= 0.5):
            raise t.fail("footprint", list(fp), "[x0, y0, x1, y1] with x1 - x0 >= 0.5 and y1 - y0 >= 0.5 (metres)")
        rooms.append(Room(
            name=room_name,
            footprint=(x0, y0, x1, y1),
            wall_height_m=t.number("wall_height_m", 0.1, 10.0, 1.5),
            wall_texture=t.string("wall_texture", "plaster", TEXTURES),
            floor_texture=t.string("floor_texture", "concrete", TEXTURES),
            kind=t.string("kind", choices=ROOM_KINDS) if "kind" in t.data else None,
        ))
    for j, b in enumerate(rooms):
        for a in rooms[:j]:
            ax0, ay0, ax1, ay1 = a.footprint
            bx0, by0, bx1, by1 = b.footprint
            if min(ax1, bx1) - max(ax0, bx0) > 1e-6 and min(ay1, by1) - max(ay0, by0) > 1e-6:
                raise WorldError(file, f"rooms[{j}].footprint", list(b.footprint),
                                 f"a rectangle that does not overlap room {a.name!r} {list(a.footprint)} (rooms may only touch)")
    room_names = [r.name for r in rooms]
    rooms_by_name = {r.name: r for r in rooms}

    doors: list[Door] = []
    for i, raw in enumerate(top.tables("doors", required=False)):
        t = _Table(file, raw, f"doors[{i}]", _DOOR_KEYS)
        between = t.raw("between", _MISSING, "a list of two room names")
        if not (isinstance(between, list) and len(between) == 2 and all(isinstance(s, str) for s in between)):
            raise t.fail("between", between, "a list of two room names")
        for k, room_name in enumerate(between):
            if room_name not in rooms_by_name:
                raise t.fail(f"between[{k}]", room_name, "the name of a room: " + ", ".join(map(repr, room_names)),
                             hint=_close_match(room_name, room_names))
        if between[0] == between[1]:
            raise t.fail("between", between, "two different rooms")
        at = t.point("at")
        width = t.number("width_m", 0.3, 5.0, 0.9)
        door = Door((between[0], between[1]), at, width)
        line = _door_line(door, rooms_by_name)
        if line is None:
            raise t.fail("between", between, "two rooms that share a wall (touching footprints)")
        axis, c, lo, hi = line
        along, across = (at[0], at[1]) if axis == "x" else (at[1], at[0])
        lo_ok, hi_ok = lo + width / 2 + WALL_THICKNESS_M / 2, hi - width / 2 - WALL_THICKNESS_M / 2
        coord = "y" if axis == "x" else "x"
        other = "x" if axis == "x" else "y"
        if abs(across - c) > DOOR_SNAP_M or not lo_ok - 1e-9 <= along <= hi_ok + 1e-9:
            span = f"{other} in [{lo_ok:g}, {hi_ok:g}]" if lo_ok <= hi_ok else f"a wall longer than {width + WALL_THICKNESS_M:g} m"
            raise t.fail("at", list(at), f"a point on the wall shared by {between[0]!r} and {between[1]!r} "
                                         f"({coord} = {c:g}, {span} for width_m = {width:g})")
        snapped = (along, c) if axis == "x" else (c, along)
        doors.append(Door(door.between, snapped, width))
    for j, b in enumerate(doors):
        for a in doors[:j]:
            if _door_line(a, rooms_by_name) == _door_line(b, rooms_by_name):
                axis = _door_line(b, rooms_by_name)[0]  # type: ignore[index]
                ia, ib = (a.at[0], b.at[0]) if axis == "x" else (a.at[1], b.at[1])
                if abs(ia - ib) < (a.width_m + b.width_m) / 2:
                    raise WorldError(file, f"doors[{j}].at", list(b.at), f"a door that does not overlap the door at {list(a.at)}")

    pt = _Table(file, top.raw("path", _MISSING, "a table [path]"), "path", _PATH_KEYS)
    path = TapePath(
        points=pt.points("points", 2),
        width_m=pt.number("width_m", 0.01, 0.5, 0.05),
        colour=pt.colour("colour", (0.10, 0.35, 0.90)),
    )
    if path.length_m <= 0.0:
        raise pt.fail("points", [list(p) for p in path.points], "points that span a path longer than 0")

    obstacles: list[Obstacle] = []
    for i, raw in enumerate(top.tables("obstacles", required=False)):
        prefix = f"obstacles[{i}]"
        if not isinstance(raw, Mapping):
            raise WorldError(file, prefix, raw, "a table")
        shape_probe = raw.get("shape", _MISSING)
        if shape_probe is _MISSING:
            raise WorldError(file, f"{prefix}.shape", None, "'box' or 'cylinder'", problem="missing")
        if shape_probe not in _OBSTACLE_KEYS:
            raise WorldError(file, f"{prefix}.shape", shape_probe, "one of 'box', 'cylinder'",
                             hint=_close_match(str(shape_probe), _OBSTACLE_KEYS))
        t = _Table(file, raw, prefix, _OBSTACLE_KEYS[shape_probe])
        ob_name = t.string("name")
        if any(o.name == ob_name for o in obstacles):
            raise t.fail("name", ob_name, "unique among the obstacles")
        cls = t.string("class")
        kwargs: dict[str, Any] = {}
        if shape_probe == "box":
            kwargs["size_m"] = t.numbers("size_m", 3, 0.0, 10.0, lo_open=True, what="full extents [sx, sy, sz] in metres")
        else:
            kwargs["radius_m"] = t.number("radius_m", 0.0, 5.0, lo_open=True)
            kwargs["height_m"] = t.number("height_m", 0.0, 10.0, lo_open=True)
        waypoints: tuple[Point, ...] = ()
        if "waypoints" in t.data:
            waypoints = t.points("waypoints", 1)
            kwargs["speed_m_s"] = t.number("speed_m_s", 0.0, 3.0, lo_open=True)
            kwargs["mode"] = t.string("mode", "loop", ("loop", "pingpong"))
            kwargs["pause_s"] = t.number("pause_s", 0.0, 3600.0, 0.0)
            kwargs["start_s"] = t.number("start_s", 0.0, 1e6, 0.0)
            kwargs["yield_m"] = t.number("yield_m", 0.0, 3.0, 0.0)
            kwargs["patience_s"] = t.number("patience_s", 0.0, 3600.0, DEFAULT_PATIENCE_S)
        else:
            for key in _MOVING_KEYS:
                if key in t.data:
                    raise t.fail(key, t.data[key], "absent unless `waypoints` is given (static obstacle)")
        obstacles.append(Obstacle(
            name=ob_name, cls=cls, shape=shape_probe, at=t.point("at"),
            yaw_deg=t.number("yaw_deg", -360.0, 360.0, 0.0),
            colour=t.colour("colour", DEFAULT_OBSTACLE_COLOURS.get(cls, _FALLBACK_OBSTACLE_COLOUR)),
            waypoints=waypoints, **kwargs,
        ))

    lighting: list[LightChange] = []
    for i, raw in enumerate(top.tables("lighting", required=False)):
        t = _Table(file, raw, f"lighting[{i}]", _LIGHT_KEYS)
        change = LightChange(
            at_s=t.number("at_s", 0.0, 1e6),
            level=t.number("level", 0.0, 2.0),
            ramp_s=t.number("ramp_s", 0.0, 3600.0, 0.0),
        )
        if lighting and change.at_s < lighting[-1].at_s + lighting[-1].ramp_s:
            prev = lighting[-1]
            raise t.fail("at_s", change.at_s, f"a time >= {prev.at_s + prev.ramp_s:g} s (the end of the previous change's ramp)")
        lighting.append(change)

    st = _Table(file, top.raw("start", _MISSING, "a table [start]"), "start", _START_KEYS)
    start = StartPose(at=st.point("at"), yaw_deg=st.number("yaw_deg", -360.0, 360.0, 0.0))
    gt = _Table(file, top.raw("goal", _MISSING, "a table [goal]"), "goal", _GOAL_KEYS)
    goal = Goal(at=gt.point("at"), radius_m=gt.number("radius_m", 0.0, 10.0, 0.3, lo_open=True),
                name=gt.string("name", "goal"))

    spec = WorldSpec(
        name=name, rooms=tuple(rooms), path=path, start=start, goal=goal, doors=tuple(doors),
        obstacles=tuple(obstacles), lighting=tuple(lighting), description=description, file=file,
    )
    _check_geometry(spec)
    return spec


def _inside_any(spec: WorldSpec, p: Point) -> bool:
    return spec.room_at(p[0], p[1]) is not None


def _check_geometry(spec: WorldSpec) -> None:
    """The cross-checks that need the whole world: things inside rooms and not overlapping."""
    file = spec.file
    rooms_text = "a point inside one of the rooms " + ", ".join(
        f"{r.name!r} {list(r.footprint)}" for r in spec.rooms)
    tol = OVERLAP_TOLERANCE_M
    walls = [(w, wall_shape(w, shrink_m=tol)) for w in spec.walls]

    for i, p in enumerate(spec.path.points):
        if not _inside_any(spec, p):
            raise WorldError(file, f"path.points[{i}]", list(p), rooms_text)
    for i, (a, b) in enumerate(zip(spec.path.points, spec.path.points[1:], strict=False)):
        for w, shape in walls:
            if shape_distance(Shape2D((a, b)), shape) <= 0:
                raise WorldError(file, f"path.points[{i + 1}]", list(b),
                                 f"a point the tape reaches from path.points[{i}] {list(a)} without crossing "
                                 f"a wall (it crosses the wall along {_wall_text(w)}); pass through a door")

    for key, p in (("start.at", spec.start.at), ("goal.at", spec.goal.at)):
        if not _inside_any(spec, p):
            raise WorldError(file, key, list(p), rooms_text)
    start_disc = Shape2D((spec.start.at,), START_CLEARANCE_M)
    for w, shape in walls:
        if shape_distance(start_disc, shape) <= 0:
            raise WorldError(file, "start.at", list(spec.start.at),
                             f"a point at least {START_CLEARANCE_M:g} m from every wall (too close to the wall along {_wall_text(w)})")

    statics = [(i, ob, obstacle_shape(ob, shrink_m=tol)) for i, ob in enumerate(spec.obstacles) if not ob.moving]
    for i, ob in enumerate(spec.obstacles):
        key = f"obstacles[{i}]"
        for j, p in enumerate(ob.route):
            if not _inside_any(spec, p):
                raise WorldError(file, f"{key}.at" if j == 0 else f"{key}.waypoints[{j - 1}]", list(p), rooms_text)
        here = obstacle_shape(ob, shrink_m=tol)
        for w, shape in walls:
            if shape_distance(here, shape) <= 0:
                raise WorldError(file, f"{key}.at", list(ob.at),
                                 f"a position where {ob.name!r} does not overlap a wall (it overlaps the wall along {_wall_text(w)})")
        if shape_distance(here, start_disc) <= 0:
            raise WorldError(file, f"{key}.at", list(ob.at),
                             f"a position where {ob.name!r} stays clear of the start pose (a disc of {START_CLEARANCE_M:g} m around start.at {list(spec.start.at)})")
        for j, other, other_shape in statics:
            # each pair of static obstacles once (from the later one); moving ones against every static
            if j == i or (not ob.moving and j > i):
                continue
            if shape_distance(here, other_shape) <= 0:
                raise WorldError(file, f"{key}.at", list(ob.at),
                                 f"a position where {ob.name!r} does not overlap obstacle {other.name!r} at {list(other.at)}")

    for i, ob in enumerate(spec.obstacles):
        if not ob.moving:
            continue
        key = f"obstacles[{i}]"
        radius = ob.plan_radius_m - tol
        vertices = [*ob.route, ob.route[0]] if ob.mode == "loop" else list(ob.route)
        for j, (a, b) in enumerate(zip(vertices, vertices[1:], strict=False)):
            sweep = Shape2D((a, b), radius)
            wkey = f"{key}.waypoints[{j}]" if j < len(ob.waypoints) else f"{key}.at"
            for w, shape in walls:
                if shape_distance(sweep, shape) <= 0:
                    raise WorldError(file, wkey, list(b),
                                     f"a point {ob.name!r} reaches from {list(a)} without touching a wall "
                                     f"(its {ob.plan_radius_m:g} m footprint sweeps into the wall along {_wall_text(w)})")
            for _, other, other_shape in statics:
                if shape_distance(sweep, other_shape) <= 0:
                    raise WorldError(file, wkey, list(b),
                                     f"a point {ob.name!r} reaches from {list(a)} without running into "
                                     f"static obstacle {other.name!r} at {list(other.at)}")


def _wall_text(w: Wall) -> str:
    if w.axis == "x":
        return f"y = {w.c:g} from x = {w.lo:g} to {w.hi:g}"
    return f"x = {w.c:g} from y = {w.lo:g} to {w.hi:g}"


# ---------------------------------------------------------------------------------------
# loading


def bundled_worlds() -> list[str]:
    """Names of the worlds shipped in ``drivers/sim/worlds/``, sorted."""
    return sorted(p.stem for p in WORLDS_DIR.glob("*.toml"))


def _display_path(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(WORLDS_DIR.parent.parent.parent))
    except ValueError:
        return str(path)


def load_world(name_or_path: str | Path) -> WorldSpec:
    """Load and validate a world: a bundled name (``"office"``), a generated one
    (``"generated:17"``, :mod:`drivers.sim.generate`) or a path to a ``.toml`` file."""
    if isinstance(name_or_path, str) and name_or_path.startswith("generated:"):
        from drivers.sim.generate import generated_world

        return generated_world(name_or_path)
    if isinstance(name_or_path, Path) or name_or_path.endswith(".toml") or "/" in name_or_path:
        path = Path(name_or_path)
        if not path.is_file():
            raise WorldNotFound(str(path), "world", str(path), "the path of an existing .toml world file")
    else:
        names = bundled_worlds()
        if name_or_path not in names:
            raise WorldNotFound(
                name_or_path, "world", name_or_path,
                "a bundled world (" + ", ".join(map(repr, names)) + "), generated:N or a path to a .toml file",
                hint=_close_match(name_or_path, names))
        path = WORLDS_DIR / f"{name_or_path}.toml"
    file = _display_path(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(file, "<toml>", str(exc), "valid TOML") from exc
    return parse_world(data, file)
