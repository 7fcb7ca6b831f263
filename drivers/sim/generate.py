"""Procedurally generated worlds: new building layouts from a seed.

``load_world("generated:17")`` (and every ``--world`` / ``--worlds`` flag that takes a world
name) builds world 17 of an endless family of buildings, the same on every machine for the
same seed: ``robot world generate --seed 17`` prints its TOML, which loads like any bundled
world (``docs/worlds.md``, "Generated worlds"). The bundled worlds are twelve hand-made
layouts; a learned model that has only seen them learns those layouts as much as the room
kinds and obstacles it is meant to learn. The generated ones add layouts by the dozen.

A building is one of two plans:

- **corridor** (3 in 4): a straight corridor 1.4-2.0 m wide with rooms on one or both sides,
  2.4-5.2 m wide and 2.4-5 m deep, each with a door onto the corridor, some with a door to
  their neighbour;
- **open**: a rectangle cut into 3-5 rooms (binary space partition), the doors a spanning
  tree of the rooms that share enough wall, plus one more now and then.

The plan is then turned by 0, 90, 180 or 270 degrees. Rooms narrower than 2 m are corridors;
one large room may be a hall; the others are offices, labs and store rooms in a shuffled
order, so every kind turns up across seeds. The tape runs through the rooms of the longest
walk the door graph holds (at most five rooms), crossing each door square to its wall, in
axis-aligned legs at least 0.6 m from the walls with 0.45 m fillets at the corners; the robot
starts on its first point facing along it and the goal is its last point. Obstacles by kind
(crates, tables, shelves and boards as ``box``; bins; chairs; people; pillars in halls) stand
at least 0.25 m from the walls, 0.2 m from each other and 0.45 m off the tape. A candidate that
fails :func:`drivers.sim.world.parse_world`'s checks is drawn again from the seed's stream,
so every seed gives a valid world.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import tomlkit

from drivers.sim.world import (
    ROOM_KIND_PALETTES,
    Obstacle,
    Shape2D,
    WorldError,
    WorldSpec,
    obstacle_shape,
    parse_world,
    shape_distance,
    wall_shape,
)

#: ``generated:N`` names world N of the family
PREFIX = "generated:"
_NAME = re.compile(r"^generated:(\d{1,9})$")
_RANGE = re.compile(r"^generated:(\d{1,9})-(\d{1,9})$")
#: the ``name`` the spec of world N carries (and the frame records of a dataset rendered from it)
_SPEC_NAME = re.compile(r"^generated_(\d{1,9})$")

GRID_M = 0.05          # coordinates are multiples of this
TAPE_MARGIN_M = 0.6    # the tape's legs keep this far from the walls
FILLET_M = 0.45        # corner radius of the tape
DOOR_STEP_M = 0.6      # the tape crosses a door from this far on one side to this far on the other
MAX_ATTEMPTS = 50
ECHO_RANGE_M = 3.9     # along the tape a wall or obstacle should lie this near ahead (the sonar hears 4 m)

#: obstacle classes by room kind (probabilities)
KIND_OBSTACLES: dict[str, dict[str, float]] = {
    "office": {"chair": 0.4, "table": 0.15, "crate": 0.1, "bin": 0.25, "person": 0.1},
    "lab": {"table": 0.3, "shelf": 0.15, "crate": 0.1, "bin": 0.2, "chair": 0.1, "person": 0.15},
    "storage": {"crate": 0.45, "shelf": 0.2, "bin": 0.2, "board": 0.05, "person": 0.1},
    "hall": {"person": 0.35, "crate": 0.15, "bin": 0.15, "chair": 0.15, "pillar": 0.15, "table": 0.05},
    "corridor": {"bin": 0.35, "board": 0.2, "crate": 0.15, "person": 0.3},
}


def is_generated_name(text: str) -> bool:
    return bool(_NAME.match(text))


def spec_name(seed: int) -> str:
    """The ``name`` of generated world ``seed``'s spec: ``generated_17`` (``generated:17`` loads it)."""
    return f"generated_{seed}"


def world_argument(name: str) -> str | None:
    """A generated world's spec name back to the name that loads it (``generated_17`` ->
    ``generated:17``); None for any other name."""
    m = _SPEC_NAME.match(name)
    return f"{PREFIX}{m.group(1)}" if m else None


def expand_generated(text: str) -> list[str] | None:
    """``generated:0-39`` -> ``["generated:0", ..., "generated:39"]``; None if ``text`` is not a range."""
    m = _RANGE.match(text)
    if not m:
        return None
    lo, hi = int(m.group(1)), int(m.group(2))
    if hi < lo:
        raise WorldError("<arguments>", "world", text, "a range generated:A-B with A <= B")
    return [f"{PREFIX}{s}" for s in range(lo, hi + 1)]


def generated_world(name: str) -> WorldSpec:
    """The :class:`WorldSpec` of ``generated:N``."""
    m = _NAME.match(name)
    if not m:
        raise WorldError("<arguments>", "world", name, "generated:N with N a non-negative integer")
    return generate_world(int(m.group(1)))[1]


def generate_world_data(seed: int) -> dict[str, Any]:
    """The TOML data of generated world ``seed`` (what :func:`world_toml` writes)."""
    return generate_world(seed)[0]


def generate_world(seed: int) -> tuple[dict[str, Any], WorldSpec]:
    """Generated world ``seed``: its TOML data and the :class:`WorldSpec` they load to."""
    if seed < 0:
        raise WorldError("<arguments>", "seed", seed, "a non-negative integer")
    rng = np.random.default_rng([0x57_0E1D, seed])
    problems = []
    for attempt in range(MAX_ATTEMPTS):
        try:
            data = _candidate(seed, rng)
            data["description"] = (f"generated world {seed} (attempt {attempt + 1}): "
                                   + ", ".join(f"{r['name']} ({r['kind']})" for r in data["rooms"]))
            spec = parse_world(data, file=f"{PREFIX}{seed}")
        except (WorldError, _Reject) as exc:
            problems.append(str(exc))
            continue
        return data, spec
    raise RuntimeError(f"generated world {seed}: no valid candidate in {MAX_ATTEMPTS} attempts; last: {problems[-1]}")


class _Reject(Exception):
    """A candidate layout that cannot hold a tape or its doors; draw again."""


def _q(v: float) -> float:
    return round(round(v / GRID_M) * GRID_M, 3)


# ---------------------------------------------------------------------------------------
# plans: rooms as (x0, y0, x1, y1) and doors as (room i, room j)


def _split_span(length: float, lo: float, hi: float, rng: np.random.Generator) -> list[float]:
    """Cut points (from 0 to ``length``) into pieces of ``lo``..``hi`` metres."""
    cuts = [0.0]
    while length - cuts[-1] > hi:
        rest = length - cuts[-1]
        step = float(rng.uniform(lo, min(hi, rest - lo)))
        cuts.append(_q(cuts[-1] + step))
    cuts.append(_q(length))
    return cuts


def _corridor_plan(rng: np.random.Generator) -> tuple[list[tuple[float, ...]], list[str | None], list[tuple[int, int]]]:
    length = _q(rng.uniform(7.0, 13.0))
    width = _q(rng.uniform(1.4, 2.0))
    below = _q(rng.uniform(2.4, 5.0)) if rng.random() < 0.7 else 0.0
    above = _q(rng.uniform(2.4, 5.0))
    rooms: list[tuple[float, ...]] = [(0.0, below, length, below + width)]
    kinds: list[str | None] = ["corridor"]
    doors: list[tuple[int, int]] = []
    for y0, y1 in ((0.0, below), (below + width, below + width + above)):
        if y1 - y0 <= 0:
            continue
        cuts = _split_span(length, 2.4, 5.2, rng)
        first = len(rooms)
        for a, b in zip(cuts, cuts[1:], strict=False):
            rooms.append((a, y0, b, y1))
            kinds.append(None)
            doors.append((0, len(rooms) - 1))
        for i in range(first, len(rooms) - 1):
            if rng.random() < 0.3:
                doors.append((i, i + 1))
    return rooms, kinds, doors


def _shared(a: Sequence[float], b: Sequence[float]) -> tuple[str, float, float, float] | None:
    """The wall two rooms share: (axis of the wall line, its coordinate, lo, hi) or None."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    for c1, c2, lo, hi in ((ax1, bx0, max(ay0, by0), min(ay1, by1)), (bx1, ax0, max(ay0, by0), min(ay1, by1))):
        if abs(c1 - c2) < 1e-6 and hi - lo > 0:
            return "y", c1, lo, hi      # a wall along y at x = c1
    for c1, c2, lo, hi in ((ay1, by0, max(ax0, bx0), min(ax1, bx1)), (by1, ay0, max(ax0, bx0), min(ax1, bx1))):
        if abs(c1 - c2) < 1e-6 and hi - lo > 0:
            return "x", c1, lo, hi      # a wall along x at y = c1
    return None


def _open_plan(rng: np.random.Generator) -> tuple[list[tuple[float, ...]], list[str | None], list[tuple[int, int]]]:
    w, h = _q(rng.uniform(6.0, 10.0)), _q(rng.uniform(5.0, 9.0))
    rects: list[tuple[float, ...]] = [(0.0, 0.0, w, h)]
    target = int(rng.integers(3, 6))
    while len(rects) < target:
        rects.sort(key=lambda r: (r[2] - r[0]) * (r[3] - r[1]))
        x0, y0, x1, y1 = rects.pop()
        along_x = (x1 - x0) >= (y1 - y0)
        span = (x1 - x0) if along_x else (y1 - y0)
        if span < 4.4:
            rects.append((x0, y0, x1, y1))
            break
        cut = _q((x0 if along_x else y0) + span * float(rng.uniform(0.35, 0.65)))
        if along_x:
            rects += [(x0, y0, cut, y1), (cut, y0, x1, y1)]
        else:
            rects += [(x0, y0, x1, cut), (x0, cut, x1, y1)]
    n = len(rects)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)
             if (s := _shared(rects[i], rects[j])) is not None and s[3] - s[2] >= 1.8]
    # a random spanning tree over the rooms that share enough wall (Kruskal on shuffled edges)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    doors = []
    spare = []
    for k in rng.permutation(len(pairs)):
        i, j = pairs[int(k)]
        if root(i) != root(j):
            parent[root(i)] = root(j)
            doors.append((i, j))
        else:
            spare.append((i, j))
    if len({root(i) for i in range(n)}) != 1:
        raise _Reject("open plan: rooms without a wall wide enough for a door")
    if spare and rng.random() < 0.4:
        doors.append(spare[0])
    return rects, [None] * n, doors


def _turn(rooms: list[tuple[float, ...]], quarter: int) -> list[tuple[float, ...]]:
    """Rotate the plan by ``quarter`` x 90 degrees about the origin and shift it back to x, y >= 0."""
    out = []
    for x0, y0, x1, y1 in rooms:
        pts = [(x0, y0), (x1, y1)]
        for _ in range(quarter):
            pts = [(-y, x) for x, y in pts]
        xs, ys = [p[0] for p in pts], [p[1] for p in pts]
        out.append((min(xs), min(ys), max(xs), max(ys)))
    mx, my = min(r[0] for r in out), min(r[1] for r in out)
    return [(_q(a - mx), _q(b - my), _q(c - mx), _q(d - my)) for a, b, c, d in out]


def _assign_kinds(rooms: Sequence[tuple[float, ...]], kinds: list[str | None], rng: np.random.Generator) -> list[str]:
    cycle = [str(k) for k in rng.permutation(["office", "lab", "storage"])]
    hall_done = False
    by_area = sorted(range(len(rooms)), key=lambda i: -(rooms[i][2] - rooms[i][0]) * (rooms[i][3] - rooms[i][1]))
    chosen: dict[int, str] = {}
    for i in by_area:
        x0, y0, x1, y1 = rooms[i]
        if kinds[i] is not None:
            chosen[i] = str(kinds[i])
        elif min(x1 - x0, y1 - y0) < 2.0:
            chosen[i] = "corridor"
        elif not hall_done and (x1 - x0) * (y1 - y0) >= 16.0 and rng.random() < 0.6:
            chosen[i] = "hall"
            hall_done = True
        else:                                   # offices, labs and store rooms in turn
            chosen[i] = cycle[sum(k in cycle for k in chosen.values()) % len(cycle)]
    return [chosen[i] for i in range(len(rooms))]


# ---------------------------------------------------------------------------------------
# doors and the tape


def _door(rooms: Sequence[tuple[float, ...]], i: int, j: int, rng: np.random.Generator) -> dict[str, Any]:
    s = _shared(rooms[i], rooms[j])
    if s is None:
        raise _Reject(f"rooms {i} and {j} share no wall")
    axis, c, lo, hi = s
    width = _q(rng.uniform(0.9, 1.2))
    a, b = lo + width / 2 + 0.35, hi - width / 2 - 0.35
    if b < a:
        raise _Reject(f"the wall between rooms {i} and {j} is too short for a door")
    along = _q(rng.uniform(a, b))
    at = [c, along] if axis == "y" else [along, c]
    return {"i": i, "j": j, "axis": axis, "at": at, "width_m": width}


def _walk(n: int, doors: Sequence[dict[str, Any]], rng: np.random.Generator) -> list[tuple[int, dict[str, Any]]]:
    """The longest simple walk through the door graph from a random end, as (room, door taken
    into it); at most five rooms."""
    adj: dict[int, list[tuple[int, dict[str, Any]]]] = {k: [] for k in range(n)}
    for d in doors:
        adj[d["i"]].append((d["j"], d))
        adj[d["j"]].append((d["i"], d))
    ends = [k for k in range(n) if len(adj[k]) == 1] or list(range(n))
    start = ends[int(rng.integers(len(ends)))]
    best: list[tuple[int, dict[str, Any]]] = [(start, {})]

    def grow(path: list[tuple[int, dict[str, Any]]]) -> None:
        nonlocal best
        if len(path) > len(best) or (len(path) == len(best) and rng.random() < 0.5):
            best = list(path)
        if len(path) == 5:
            return
        for nxt, d in adj[path[-1][0]]:
            if all(nxt != p[0] for p in path):
                grow([*path, (nxt, d)])

    grow([(start, {})])
    if len(best) < 2:
        raise _Reject("the door graph has no walk of two rooms")
    return best


def _inner(room: Sequence[float], margin: float = TAPE_MARGIN_M) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = room
    return x0 + margin, y0 + margin, x1 - margin, y1 - margin


def _crossing(door: dict[str, Any], into: Sequence[float]) -> tuple[int, int, list[float], list[float]]:
    """(axis index of the crossing, direction, approach point, exit point) for the door into room ``into``."""
    k = 0 if door["axis"] == "y" else 1        # a wall along y is crossed along x
    x0, y0, x1, y1 = into
    centre = ((x0 + x1) / 2, (y0 + y1) / 2)
    sign = 1 if centre[k] > door["at"][k] else -1
    a, b = list(door["at"]), list(door["at"])
    a[k] -= sign * DOOR_STEP_M
    b[k] += sign * DOOR_STEP_M
    return k, sign, a, b


def _route(rooms: Sequence[tuple[float, ...]], walk: Sequence[tuple[int, dict[str, Any]]],
           rng: np.random.Generator) -> list[list[float]]:
    """Axis-aligned tape corners along ``walk``."""
    first = rooms[walk[0][0]]
    k, sign, a, _ = _crossing(walk[1][1], rooms[walk[1][0]])
    box = _inner(first)
    start = list(a)
    start[k] = box[0 + k] if sign > 0 else box[2 + k]     # the far side of the first room
    if abs(start[k] - a[k]) < 1.0:
        raise _Reject("the first room is too shallow for a start before its door")
    pts: list[list[float]] = [start]
    other = 1 - k
    offset = float(rng.uniform(box[other], box[2 + other]))
    if rng.random() < 0.5 and abs(offset - start[other]) > 0.8:    # start off the door's line
        s2 = list(start)
        s2[other] = offset
        c1, c2 = list(s2), list(start)
        c1[k] = c2[k] = start[k] + sign * 0.5 * abs(a[k] - start[k])
        pts = [s2, c1, c2]
    heading = (k, sign)
    for step in range(1, len(walk)):
        room = rooms[walk[step - 1][0]]
        k, sign, a, b = _crossing(walk[step][1], rooms[walk[step][0]])
        box = _inner(room)
        p = pts[-1]
        if step > 1:
            hk, hs = heading
            if hk == k:
                if abs(p[1 - k] - a[1 - k]) > 1e-6:
                    same_wall = hs != sign
                    m = p[k] + hs * 0.8 if same_wall else (p[k] + a[k]) / 2
                    m = min(max(m, box[k]), box[2 + k])
                    c1, c2 = list(p), list(a)
                    c1[k], c2[k] = m, m
                    pts += [c1, c2]
            else:
                c = [0.0, 0.0]
                c[hk], c[k] = a[hk], p[k]
                if (c[hk] - p[hk]) * hs < 0.3:                # the door is behind: go in, across, back
                    deeper = list(p)
                    deeper[hk] = min(max(p[hk] + hs * 0.8, box[hk]), box[2 + hk])
                    q = list(deeper)
                    q[k] = a[k]
                    pts += [deeper, q]
                else:
                    pts.append(c)
        pts += [a, b]
        heading = (k, sign)
    last = rooms[walk[-1][0]]
    k, sign = heading
    box = _inner(last)
    end = list(pts[-1])
    end[k] = box[2 + k] if sign > 0 else box[k]
    if abs(end[k] - pts[-1][k]) < 0.4:
        raise _Reject("the last room is too shallow past its door")
    pts.append(end)
    out = [pts[0]]
    for p in pts[1:]:                                       # merge repeats and straight runs
        if math.dist(p, out[-1]) < 1e-6:
            continue
        if len(out) >= 2 and _collinear(out[-2], out[-1], p):
            out[-1] = p
        else:
            out.append(p)
    return out


def _collinear(a: Sequence[float], b: Sequence[float], c: Sequence[float]) -> bool:
    cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
    dot = (b[0] - a[0]) * (c[0] - b[0]) + (b[1] - a[1]) * (c[1] - b[1])
    return abs(cross) < 1e-9 and dot > 0


def fillet(points: Sequence[Sequence[float]], radius: float = FILLET_M, segments: int = 6) -> list[list[float]]:
    """Round each corner of a polyline with a circular arc of ``radius`` (less where the legs
    are short: at most 0.45 of either leg), ``segments`` chords per arc."""
    pts = [list(map(float, p)) for p in points]
    out = [pts[0]]
    for prev, here, nxt in zip(pts, pts[1:], pts[2:], strict=False):
        u = np.subtract(here, prev)
        v = np.subtract(nxt, here)
        lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        u, v = u / lu, v / lv
        turn = math.atan2(u[0] * v[1] - u[1] * v[0], float(np.dot(u, v)))
        if abs(turn) < 1e-6:
            out.append(here)
            continue
        t = math.tan(abs(turn) / 2)
        r = min(radius, 0.45 * lu / t, 0.45 * lv / t)
        d = r * t                                           # tangent length
        p1 = np.asarray(here) - u * d
        normal = np.array([-u[1], u[0]]) * (1 if turn > 0 else -1)
        centre = p1 + normal * r
        a0 = math.atan2(p1[1] - centre[1], p1[0] - centre[0])
        for s in range(segments + 1):
            ang = a0 + turn * s / segments
            out.append([centre[0] + r * math.cos(ang), centre[1] + r * math.sin(ang)])
    out.append(pts[-1])
    return [[round(x, 3), round(y, 3)] for x, y in out]


def _ray_rect(origin: Sequence[float], d: Sequence[float], rect: Sequence[float]) -> float:
    """Distance along the unit ray to an axis-aligned rectangle (cx, cy, hx, hy); inf if missed."""
    t0, t1 = -math.inf, math.inf
    for k in (0, 1):
        lo, hi = rect[k] - rect[2 + k], rect[k] + rect[2 + k]
        if abs(d[k]) < 1e-12:
            if not lo <= origin[k] <= hi:
                return math.inf
            continue
        a, b = (lo - origin[k]) / d[k], (hi - origin[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t0 if t1 >= max(t0, 0.0) and t0 >= 0 else math.inf


def _ray_obstacle(origin: Sequence[float], d: Sequence[float], ob: Obstacle) -> float:
    """Distance along the unit ray to a static obstacle's footprint; inf if missed."""
    ox, oy = origin[0] - ob.at[0], origin[1] - ob.at[1]
    if ob.shape == "cylinder":
        r = float(ob.radius_m or 0.0)
        b = ox * d[0] + oy * d[1]
        disc = b * b - (ox * ox + oy * oy - r * r)
        if disc < 0:
            return math.inf
        t = -b - math.sqrt(disc)
        return t if t >= 0 else math.inf
    yaw = math.radians(ob.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    local_o = (c * ox + s * oy, -s * ox + c * oy)
    local_d = (c * d[0] + s * d[1], -s * d[0] + c * d[1])
    sx, sy = ob.size_m[0] / 2, ob.size_m[1] / 2
    return _ray_rect(local_o, local_d, (0.0, 0.0, sx, sy))


def longest_echo_gap(spec: WorldSpec, step_m: float = 0.05) -> float:
    """The longest stretch of tape (m) along which, looking along it, no wall or static
    obstacle lies within :data:`ECHO_RANGE_M`: where the sonar would hear nothing and the
    robot stop (``no_echo``). The bundled worlds keep to it by design (every straight leg
    faces a wall or a pillar less than 4 m ahead)."""
    rects = [w.rect for w in spec.walls]
    statics = [ob for ob in spec.obstacles if not ob.moving]
    longest = run = 0.0
    pts = spec.path.points
    for a, b in zip(pts, pts[1:], strict=False):
        length = math.dist(a, b)
        if length <= 0:
            continue
        d = ((b[0] - a[0]) / length, (b[1] - a[1]) / length)
        for f in np.arange(0.0, length, step_m):
            o = (a[0] + d[0] * f, a[1] + d[1] * f)
            near = min(min(_ray_rect(o, d, r) for r in rects),
                       min((_ray_obstacle(o, d, ob) for ob in statics), default=math.inf))
            run = run + step_m if near > ECHO_RANGE_M else 0.0
            longest = max(longest, run)
    return longest


# ---------------------------------------------------------------------------------------
# obstacles


def _obstacle(kind: str, rng: np.random.Generator) -> dict[str, Any]:
    """Class, shape and size of one obstacle of ``kind`` (a catalogue entry of :data:`KIND_OBSTACLES`)."""
    u = rng.uniform
    axis_yaw = float(rng.choice([0.0, 90.0]))
    if kind == "crate":
        return {"class": "box", "shape": "box", "size_m": [_q(u(0.35, 0.9)), _q(u(0.35, 0.9)), _q(u(0.3, 0.9))],
                "yaw_deg": round(float(u(-45, 45)), 1)}
    if kind == "table":
        return {"class": "box", "shape": "box", "size_m": [_q(u(1.0, 1.8)), _q(u(0.6, 0.9)), _q(u(0.70, 0.80))],
                "yaw_deg": axis_yaw}
    if kind == "shelf":
        return {"class": "box", "shape": "box", "size_m": [_q(u(0.3, 0.45)), _q(u(1.0, 1.8)), _q(u(1.0, 1.9))],
                "yaw_deg": axis_yaw}
    if kind == "board":
        return {"class": "box", "shape": "box", "size_m": [_q(u(0.1, 0.2)), _q(u(0.6, 1.0)), _q(u(0.4, 0.7))],
                "yaw_deg": axis_yaw}
    if kind == "chair":
        side = _q(u(0.40, 0.50))
        return {"class": "chair", "shape": "box", "size_m": [side, side, _q(u(0.80, 0.95))],
                "yaw_deg": round(float(u(-180, 180)), 1)}
    if kind == "bin":
        return {"class": "bin", "shape": "cylinder", "radius_m": _q(u(0.12, 0.25)), "height_m": _q(u(0.35, 0.8))}
    if kind == "pillar":
        side = _q(u(0.3, 0.6))
        return {"class": "pillar", "shape": "box", "size_m": [side, side, 2.5]}
    return {"class": "person", "shape": "cylinder", "radius_m": _q(u(0.18, 0.25)), "height_m": _q(u(1.5, 1.9)),
            "yaw_deg": round(float(u(-180, 180)), 1)}


def _as_obstacle(name: str, raw: dict[str, Any]) -> Obstacle:
    return Obstacle(name=name, cls=raw["class"], shape=raw["shape"], at=tuple(raw["at"]),
                    size_m=tuple(raw["size_m"]) if "size_m" in raw else None,
                    radius_m=raw.get("radius_m"), height_m=raw.get("height_m"), yaw_deg=raw.get("yaw_deg", 0.0))


def _place_obstacles(spec: WorldSpec, kinds: Sequence[str], rng: np.random.Generator) -> list[dict[str, Any]]:
    walls = [wall_shape(w) for w in spec.walls]
    tape = [Shape2D((a, b), 0.0) for a, b in zip(spec.path.points, spec.path.points[1:], strict=False)]
    keep_clear = [Shape2D((spec.start.at,), 0.5), Shape2D((spec.goal.at,), 0.5)]
    placed: list[Shape2D] = []
    out: list[dict[str, Any]] = []
    counts: dict[str, int] = {}
    for room, kind in zip(spec.rooms, kinds, strict=True):
        w, h = room.size_m
        n = int(np.clip(round(w * h / 6.0) + int(rng.integers(0, 3)), 1, 6))
        mix = KIND_OBSTACLES[kind]
        names, probs = list(mix), np.array(list(mix.values()))
        for _ in range(n):
            what = str(rng.choice(names, p=probs / probs.sum()))
            for _attempt in range(40):
                x0, y0, x1, y1 = room.footprint
                at = (_q(rng.uniform(x0 + 0.3, x1 - 0.3)), _q(rng.uniform(y0 + 0.3, y1 - 0.3)))
                raw = {**_obstacle(what, rng), "at": list(at)}
                shape = obstacle_shape(_as_obstacle("candidate", raw))
                if (all(shape_distance(shape, s) > 0.25 for s in walls)
                        and all(shape_distance(shape, s) > 0.2 for s in placed)
                        and all(shape_distance(shape, s) > 0.45 for s in tape)
                        and all(shape_distance(shape, s) > 0.0 for s in keep_clear)):
                    cls = raw["class"]
                    counts[cls] = counts.get(cls, 0) + 1
                    out.append({"name": f"{cls} {counts[cls]}", **raw})
                    placed.append(shape)
                    break
    return out


# ---------------------------------------------------------------------------------------
# the world


def _candidate(seed: int, rng: np.random.Generator) -> dict[str, Any]:
    rooms, kinds, pairs = _corridor_plan(rng) if rng.random() < 0.75 else _open_plan(rng)
    quarter = int(rng.integers(4))
    rooms = _turn(rooms, quarter)
    names_kinds = _assign_kinds(rooms, kinds, rng)
    doors = [_door(rooms, i, j, rng) for i, j in pairs]
    walk = _walk(len(rooms), doors, rng)
    corners = _route(rooms, walk, rng)
    points = fillet(corners)
    count: dict[str, int] = {}
    names = []
    for kind in names_kinds:
        count[kind] = count.get(kind, 0) + 1
        names.append(f"{kind.capitalize()} {count[kind]}")
    room_tables = []
    for name, kind, (x0, y0, x1, y1) in zip(names, names_kinds, rooms, strict=True):
        palette = ROOM_KIND_PALETTES[kind]
        room_tables.append({
            "name": name, "kind": kind, "footprint": [x0, y0, x1, y1],
            "wall_height_m": round(float(rng.uniform(*palette.wall_height_m)), 2),
            "wall_texture": str(rng.choice(palette.walls)), "floor_texture": str(rng.choice(palette.floors)),
        })
    door_tables = [{"between": [names[d["i"]], names[d["j"]]], "at": d["at"], "width_m": d["width_m"]} for d in doors]
    first = corners[1]
    yaw = math.degrees(math.atan2(first[1] - corners[0][1], first[0] - corners[0][0]))
    data: dict[str, Any] = {
        "name": spec_name(seed),
        "description": "",
        "rooms": room_tables,
        "doors": door_tables,
        "path": {"width_m": 0.05, "points": points},
        "start": {"at": points[0], "yaw_deg": round(yaw, 1)},
        "goal": {"at": points[-1], "radius_m": 0.3},
    }
    spec = parse_world(data, file=f"{PREFIX}{seed}")
    data["obstacles"] = _place_obstacles(spec, names_kinds, rng)
    if rng.random() < 0.4:
        at = round(float(rng.uniform(10.0, 60.0)), 1)
        data["lighting"] = [{"at_s": at, "level": round(float(rng.uniform(0.4, 0.8)), 2),
                             "ramp_s": round(float(rng.uniform(0.0, 5.0)), 1)}]
    return data


def world_toml(data: dict[str, Any]) -> str:
    """World data (tables, arrays of tables, scalars and lists) as TOML text (tomlkit)."""
    return tomlkit.dumps(data)
