"""Where the robot is on its map: a Monte Carlo localization (a particle filter).

The map is a world file (:mod:`drivers.sim.world`, the same TOML the simulator builds its
world from): its rooms with their kinds, its walls with their doors, and its standing
obstacles. Each particle is a pose (x, y, yaw) and the turn its dead reckoning makes
unasked per metre driven (``drift``): the firmware integrates its commands, not wheel
encoders, and an untrimmed motor pair turns the robot a little on every metre the commands
call straight. Each particle carries its own drift, so the filter learns the robot's.

- **Motion** (:meth:`MonteCarloLocalizer.predict`): the dead reckoning's motion since the last
  update, with the particle's drift added to its turn, and noise in proportion to the distance
  and the turn (the odometry motion model of Thrun, Burgard and Fox, *Probabilistic
  Robotics*, section 5.4). A particle whose centre comes within ``wall_margin_m`` of a wall, or
  leaves every room, has its weight cut by ``blocked_weight``: robots do not drive through walls.
- **Sonar** (:meth:`MonteCarloLocalizer.update_range`): the HC-SR04's reading against the
  range the map gives from the particle's sonar, cast over the cone (five rays in plan view;
  the echo of a surface met at more than ``max_incidence_deg`` from its normal is lost, and
  nothing beyond 4 m answers). A beam model mixes a Gaussian about the expected range, an
  exponential for something nearer that the map does not hold (a walker, a bag on the floor)
  and a uniform for the odd wrong echo (section 6.3 of the book). A ``NO_ECHO`` is likely where
  the map has nothing within range, and possible anywhere (a soft surface, a grazing wall).
- **Room** (:meth:`MonteCarloLocalizer.update_place`): the room CNN's probabilities for the
  frame, each particle taking the probability of its room's class (the room's kind for a
  kinds model, its name for a one-building model), raised to ``place_weight`` (frames a few
  tenths of a second apart are not independent) and floored.
- **Tape** (:meth:`MonteCarloLocalizer.update_path`): the path follower's look-ahead point
  must lie on the map's tape.
- **Recovery** (``recover_max``, off by default): when the data stop fitting the belief, some
  particles are drawn afresh about it (augmented MCL).
- The measurements are taken only once the robot has moved (:meth:`MonteCarloLocalizer.step`).
- **Resampling**: low-variance (systematic) resampling when the effective sample size falls
  under ``resample_ess`` of the particles.

Everything is numpy over the particle array, and the rays are cast by a Numba kernel
(:func:`kernels.cast_rays`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from drivers.types import SONAR_MAX_RANGE_M, SONAR_MIN_RANGE_M, Range, RangeState

if TYPE_CHECKING:
    from drivers.sim.world import WorldSpec
    from robot.config import LocalizeConfig
    from robot.perception.motion import PlanarMotion
    from robot.perception.place import PlaceEstimate
    from robot.state import PathEstimate

#: ray directions across the sonar's cone, in plan view, as fractions of its half angle
CONE_FRACTIONS = (-1.0, -0.5, 0.0, 0.5, 1.0)
#: sides of the polygon that stands for a cylindrical obstacle on the map
CYLINDER_SIDES = 12
#: a chair echoes from its legs, squares this wide in its box's corners: the sonar, a few
#: centimetres up, passes under the seat and between the legs
CHAIR_LEG_M = 0.036


@dataclass(frozen=True, slots=True)
class MapRoom:
    name: str
    kind: str | None
    #: (x0, y0, x1, y1), metres
    footprint: tuple[float, float, float, float]


class FloorMap:
    """The plan view the localization works on: the faces the sonar can echo from (wall faces
    and standing obstacles' outlines, as segments), the walls' rectangles, the rooms, the tape
    the robot follows, and the start pose the world file gives."""

    def __init__(self, name: str, segments: np.ndarray, walls: np.ndarray, rooms: tuple[MapRoom, ...],
                 start: tuple[float, float, float], tape: np.ndarray | None = None) -> None:
        if segments.ndim != 2 or segments.shape[1] != 4:
            raise ValueError(f"FloorMap: segments must be (M, 4) x0, y0, x1, y1; got shape {segments.shape}")
        if not rooms:
            raise ValueError(f"FloorMap {name!r}: needs at least one room")
        self.name = name
        self.segments = np.ascontiguousarray(segments, dtype=np.float64)
        #: (K, 4) x0, y0, x1, y1 of every wall at full thickness
        self.walls = np.ascontiguousarray(walls, dtype=np.float64).reshape(-1, 4)
        self.rooms = rooms
        self.start = start
        #: (P, 2) the tape's polyline (empty: the map has no tape)
        self.tape = np.zeros((0, 2)) if tape is None else np.asarray(tape, dtype=np.float64).reshape(-1, 2)
        #: (R, 4) x0, y0, x1, y1 of every room, in file order
        self.footprints = np.array([r.footprint for r in rooms], dtype=np.float64)

    @classmethod
    def from_world(cls, spec: WorldSpec, *, static_obstacles: bool = True) -> FloorMap:
        """The map of a world: its walls, and with ``static_obstacles`` the outlines of the
        obstacles that do not walk (a robot's map holds the furniture, not the people), a
        chair as its four legs (:data:`CHAIR_LEG_M`)."""
        from drivers.sim.world import obstacle_shape, rect_shape

        segments: list[tuple[float, float, float, float]] = []
        walls = []
        for wall in spec.walls:
            cx, cy, hx, hy = wall.rect
            x0, y0, x1, y1 = cx - hx, cy - hy, cx + hx, cy + hy
            walls.append((x0, y0, x1, y1))
            segments += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
        if static_obstacles:
            for ob in spec.obstacles:
                if ob.moving or ob.cls == "person":
                    continue
                shape = obstacle_shape(ob)
                if ob.cls == "chair" and ob.shape == "box" and ob.size_m is not None:
                    sx, sy, _ = ob.size_m
                    c, s = math.cos(math.radians(ob.yaw_deg)), math.sin(math.radians(ob.yaw_deg))
                    for ix in (-1, 1):
                        for iy in (-1, 1):
                            u, v = ix * (sx / 2 - CHAIR_LEG_M / 2), iy * (sy / 2 - CHAIR_LEG_M / 2)
                            leg = rect_shape(ob.at[0] + c * u - s * v, ob.at[1] + s * u + c * v, CHAIR_LEG_M / 2,
                                             CHAIR_LEG_M / 2, math.radians(ob.yaw_deg))
                            pts = [*leg.points, leg.points[0]]
                            segments += [(p[0], p[1], q[0], q[1]) for p, q in zip(pts, pts[1:], strict=False)]
                    continue
                if shape.radius_m > 0:
                    (ox, oy), r = shape.points[0], shape.radius_m
                    a = np.linspace(0.0, 2 * math.pi, CYLINDER_SIDES + 1)
                    pts = list(zip(ox + r * np.cos(a), oy + r * np.sin(a), strict=True))
                else:
                    pts = [*shape.points, shape.points[0]]
                segments += [(p[0], p[1], q[0], q[1]) for p, q in zip(pts, pts[1:], strict=False)]
        rooms = tuple(MapRoom(r.name, r.kind, r.footprint) for r in spec.rooms)
        start = (spec.start.at[0], spec.start.at[1], spec.start.yaw_rad)
        return cls(spec.name, np.array(segments, dtype=np.float64).reshape(-1, 4), np.array(walls), rooms, start,
                   tape=np.array(spec.path.points, dtype=np.float64))

    @classmethod
    def load(cls, name_or_path: str, *, static_obstacles: bool = True) -> FloorMap:
        """A bundled world's name or a world TOML file (errors name the file and key)."""
        from drivers.sim.world import load_world

        return cls.from_world(load_world(name_or_path), static_obstacles=static_obstacles)

    # -- queries (vectorised over poses) ---------------------------------------------------
    def cast(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, *, cos_max_incidence: float,
             max_range_m: float = SONAR_MAX_RANGE_M) -> np.ndarray:
        """The distance along each ray (x, y, yaw: equal-shaped arrays) to the nearest segment
        met within ``cos_max_incidence`` of its normal, ``inf`` where none lies within
        ``max_range_m`` (:func:`kernels.cast_rays`)."""
        from kernels import cast_rays

        origins = np.ascontiguousarray(np.stack([np.ravel(x), np.ravel(y)], axis=1), dtype=np.float64)
        headings = np.ascontiguousarray(np.ravel(yaw), dtype=np.float64)
        out = cast_rays(origins, headings, self.segments, cos_max_incidence=cos_max_incidence, max_range_m=max_range_m)
        return out.reshape(np.shape(x))

    def room_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The index of the first room holding each point (file order), -1 for none."""
        inside = _inside(x, y, self.footprints)
        return np.where(inside.any(axis=1), inside.argmax(axis=1), -1)

    def blocked(self, x: np.ndarray, y: np.ndarray, margin_m: float) -> np.ndarray:
        """Whether each point lies within ``margin_m`` of a wall or outside every room."""
        return _inside(x, y, self.walls, margin_m).any(axis=1) | (self.room_index(x, y) < 0)

    def tape_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Each point's distance to the tape's polyline (``inf`` without a tape)."""
        if len(self.tape) < 2:
            return np.full(np.shape(x), np.inf)
        a, b = self.tape[:-1], self.tape[1:]
        e = b - a
        length2 = np.maximum((e * e).sum(axis=1), 1e-12)
        px, py = x[:, None] - a[None, :, 0], y[:, None] - a[None, :, 1]
        u = np.clip((px * e[None, :, 0] + py * e[None, :, 1]) / length2[None], 0.0, 1.0)
        dx, dy = px - u * e[None, :, 0], py - u * e[None, :, 1]
        return np.sqrt((dx * dx + dy * dy).min(axis=1))

    @property
    def tape_length_m(self) -> float:
        """The tape's length along its polyline."""
        return float(np.hypot(*np.diff(self.tape, axis=0).T).sum()) if len(self.tape) > 1 else 0.0


def _inside(x: np.ndarray, y: np.ndarray, rects: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """(points, rects): whether each point lies inside each (x0, y0, x1, y1) rectangle grown by
    ``margin_m`` (edges included)."""
    x, y = x[:, None], y[:, None]
    return ((x >= rects[None, :, 0] - margin_m) & (x <= rects[None, :, 2] + margin_m)
            & (y >= rects[None, :, 1] - margin_m) & (y <= rects[None, :, 3] + margin_m))


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """The localization's belief at ``t``: the particles' weighted mean pose (metres, radians,
    map frame), its spread, the room holding most of the weight and that weight's share."""

    t: float
    x: float
    y: float
    yaw: float
    #: the position's spread: the square root of the largest eigenvalue of its covariance
    sigma_m: float
    sigma_yaw_rad: float
    room: str | None
    room_probability: float
    #: the effective sample size over the particle count (1: all weights equal)
    ess: float
    #: the particles' mean dead-reckoning drift, rad per metre driven (the robot's own)
    drift_rad_m: float
    #: how many sonar readings, room frames and path estimates it has taken so far, and how
    #: many particles it has drawn afresh (see :meth:`MonteCarloLocalizer._weigh`)
    ranges: int = 0
    places: int = 0
    paths: int = 0
    redrawn: int = 0


class MonteCarloLocalizer:
    """The particle filter (see the module's docstring); ``cfg`` is ``[localize]``."""

    def __init__(self, floor_map: FloorMap, cfg: LocalizeConfig, *, sonar_x_m: float, sonar_cone_deg: float = 15.0,
                 seed: int = 0) -> None:
        self.map = floor_map
        self.cfg = cfg
        self.sonar_x_m = sonar_x_m
        self._cone = np.radians(sonar_cone_deg / 2) * np.asarray(CONE_FRACTIONS)
        self._cos_incidence = math.cos(math.radians(cfg.max_incidence_deg))
        self._rng = np.random.default_rng(seed)
        self.n = cfg.particles
        self.t: float | None = None
        self.reset()

    def reset(self, pose: tuple[float, float, float] | None = None) -> None:
        """Particles about ``pose`` (default the map's start) with the configured spread, or over
        every room's floor with ``start = "global"`` (and no ``pose``)."""
        cfg, rng, n = self.cfg, self._rng, self.n
        if pose is None and cfg.start == "global":
            rooms = self.map.footprints
            area = (rooms[:, 2] - rooms[:, 0]) * (rooms[:, 3] - rooms[:, 1])
            pick = rng.choice(len(rooms), size=n, p=area / area.sum())
            x = rng.uniform(rooms[pick, 0], rooms[pick, 2])
            y = rng.uniform(rooms[pick, 1], rooms[pick, 3])
            yaw = rng.uniform(-math.pi, math.pi, n)
        else:
            x0, y0, yaw0 = self.map.start if pose is None else pose
            x = x0 + rng.normal(0.0, cfg.start_sigma_m, n)
            y = y0 + rng.normal(0.0, cfg.start_sigma_m, n)
            yaw = yaw0 + rng.normal(0.0, cfg.start_sigma_rad, n)
        self.x, self.y, self.yaw = x, y, yaw
        self.drift = rng.normal(0.0, cfg.drift_sigma_rad_m, n)
        self.w = np.full(n, 1.0 / n)
        self.ranges = self.places = self.paths = self.redrawn = 0
        self._averages: dict[str, tuple[float, float]] = {}
        #: a measurement update has been made; the motion since the last one
        self._updated = False
        self._moved_m = self._turned_rad = 0.0

    # -- the filter's steps ------------------------------------------------------------------
    def step(self, t: float, motion: PlanarMotion | None, reading: Range | None = None,
             path: PathEstimate | None = None, place: PlaceEstimate | None = None,
             classes: tuple[str, ...] = ()) -> PoseEstimate:
        """One step of the firmware's ``localize`` task: predict by ``motion`` to ``t``, then, if
        the robot has moved ``update_min_m`` or turned ``update_min_rad`` since the last
        measurement update (or there has been none), weigh by the sonar reading, the path
        estimate and the room CNN's frame it is given (each may be ``None``); returns the
        belief. A robot standing still takes no measurements: the same wall read again and
        again would shrink the cloud to a point (AMCL's ``update_min_d`` and ``update_min_a``)."""
        self.predict(t, motion)
        if self._updated and self._moved_m < self.cfg.update_min_m and self._turned_rad < self.cfg.update_min_rad:
            return self.estimate(t)
        if reading is not None:
            self.update_range(reading)
        if path is not None:
            self.update_path(path)
        if place is not None and classes:
            self.update_place(place, classes)
        self._updated, self._moved_m, self._turned_rad = True, 0.0, 0.0
        return self.estimate(t)

    def predict(self, t: float, motion: PlanarMotion | None) -> None:
        """Move the particles by the dead reckoning's ``motion`` (made since the last step, in the
        robot's frame then); ``None`` (the motion is not known: a gap in the odometry) spreads
        them by ``lost_sigma_m`` and ``lost_sigma_rad`` instead."""
        cfg, rng, n = self.cfg, self._rng, self.n
        self.t = t
        if motion is None:
            self._moved_m = self._turned_rad = math.inf  # the next measurements are due
            self.x = self.x + rng.normal(0.0, cfg.lost_sigma_m, n)
            self.y = self.y + rng.normal(0.0, cfg.lost_sigma_m, n)
            self.yaw = self.yaw + rng.normal(0.0, cfg.lost_sigma_rad, n)
        else:
            dist = math.hypot(motion.dx_m, motion.dy_m)
            if dist < 1e-6 and abs(motion.dtheta_rad) < 1e-6:
                return
            self._moved_m += dist
            self._turned_rad += abs(motion.dtheta_rad)
            # the odometry motion model: a turn, a straight move, a turn (each noisy), with
            # the particle's own drift added to the turn
            heading = math.atan2(motion.dy_m, motion.dx_m) if dist > 1e-6 else 0.0
            if motion.dx_m < 0:  # backing up: the straight move goes backwards
                heading = math.atan2(-motion.dy_m, -motion.dx_m)
                dist = -dist
            rot1, rot2 = heading, motion.dtheta_rad - heading
            turn_sigma = cfg.turn_noise * (abs(rot1) + abs(rot2)) + cfg.turn_per_m_sigma_rad * abs(dist)
            drift = self.drift * abs(dist)
            r1 = rot1 + drift / 2 + rng.normal(0.0, turn_sigma / 2 + 1e-9, n)
            d = dist * (1.0 + rng.normal(0.0, cfg.distance_noise, n))
            r2 = rot2 + drift / 2 + rng.normal(0.0, turn_sigma / 2 + 1e-9, n)
            self.x = self.x + d * np.cos(self.yaw + r1)
            self.y = self.y + d * np.sin(self.yaw + r1)
            self.yaw = self.yaw + r1 + r2
            self.drift = self.drift + rng.normal(0.0, cfg.drift_walk_rad_m * math.sqrt(abs(dist)) + 1e-12, n)
        self.yaw = (self.yaw + math.pi) % (2 * math.pi) - math.pi
        blocked = self.map.blocked(self.x, self.y, cfg.wall_margin_m)
        if blocked.any():
            self._weigh(np.where(blocked, cfg.blocked_weight, 1.0))

    def expected_ranges(self) -> np.ndarray:
        """(particles, rays): the range the map gives along each ray of each particle's sonar
        cone (``inf``: no echo along that ray)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        sx, sy = self.x + self.sonar_x_m * c, self.y + self.sonar_x_m * s
        k = len(self._cone)
        rays = self.map.cast(np.repeat(sx, k), np.repeat(sy, k), (self.yaw[:, None] + self._cone[None, :]).ravel(),
                             cos_max_incidence=self._cos_incidence)
        return rays.reshape(self.n, k)

    def expected_range(self) -> np.ndarray:
        """The range the map gives from each particle's sonar: the nearest over the cone
        (``inf``: no echo)."""
        return self.expected_ranges().min(axis=1)

    def range_likelihood(self, reading: Range, expected: np.ndarray) -> np.ndarray | None:
        """The beam model's likelihood of ``reading`` at each particle, from the ranges along its
        cone's rays (``expected``, particles x rays; ``None``: a failed ping says nothing).

        The hit term is half a Gaussian about the nearest ray's range and half the mean of the
        Gaussians about every ray's: the sonar answers with the nearest echo, but a thin or
        small surface at the cone's edge (a chair's leg, a door's frame) echoes on one ping
        and not the next, and the reading is then a further ray's."""
        cfg = self.cfg
        expected = np.asarray(expected, dtype=np.float64).reshape(self.n, -1)
        nearest = expected.min(axis=1)
        if reading.state is RangeState.NO_ECHO:
            return np.where(np.isinf(nearest), 1.0 - cfg.no_echo_miss, cfg.no_echo_miss)
        if reading.state is not RangeState.VALID or reading.range_m is None:
            return None
        z = float(reading.range_m)
        if not SONAR_MIN_RANGE_M <= z <= SONAR_MAX_RANGE_M:
            return None
        sigma = math.hypot(cfg.range_sigma_m, reading.sigma_m)

        def gauss(r: np.ndarray) -> np.ndarray:
            with np.errstate(invalid="ignore"):
                g = np.exp(-0.5 * ((z - r) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
            return np.where(np.isfinite(r), g, 0.0)

        hit = 0.5 * gauss(nearest) + 0.5 * gauss(expected).mean(axis=1)
        r = np.where(np.isfinite(nearest), nearest, SONAR_MAX_RANGE_M)
        rate = cfg.range_short_rate_1_m
        # something the map does not hold, nearer than the map's surface (normalised on [0, r])
        short = np.where(z <= r, rate * math.exp(-rate * z) / (1.0 - np.exp(-rate * r)), 0.0)
        return cfg.range_hit * hit + cfg.range_short * short + cfg.range_random / SONAR_MAX_RANGE_M

    def update_range(self, reading: Range) -> bool:
        """Weigh the particles by the sonar ``reading``; returns whether it was taken."""
        likelihood = self.range_likelihood(reading, self.expected_ranges())
        if likelihood is None:
            return False
        self._weigh(likelihood, "range")
        self.ranges += 1
        return True

    def update_path(self, estimate: PathEstimate) -> bool:
        """Weigh the particles by the path follower's look-ahead point: where the camera sees the
        tape, the map's tape must be. The point (robot frame) is put on the map from each
        particle's pose, and scored by its distance to the tape: a Gaussian of
        ``path_sigma_m``, over a floor of ``path_outlier`` (a mask that took something else for
        tape, a tape seen across a corner). One point ahead ties the robot's offset across the
        tape to its heading; as it drives on, a wrong heading takes the point off the tape, so
        over a few steps it pins both: what the sonar, pointed ahead, cannot see on a straight
        run towards a wall. Returns whether it was taken."""
        cfg = self.cfg
        if cfg.path_sigma_m <= 0 or len(self.map.tape) < 2 or not estimate.found or not estimate.frame_ok:
            return False
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        tx, ty = estimate.target_x_m, estimate.target_y_m
        d = self.map.tape_distance(self.x + c * tx - s * ty, self.y + s * tx + c * ty)
        self._weigh(np.exp(-0.5 * (d / cfg.path_sigma_m) ** 2) + cfg.path_outlier, "path")
        self.paths += 1
        return True

    def room_classes(self, classes: tuple[str, ...]) -> np.ndarray:
        """For each map room, the index of its class among ``classes`` (its name if the model
        knows rooms by name, else its kind), -1 for a room the model does not know."""
        out = []
        for room in self.map.rooms:
            if room.name in classes:
                out.append(classes.index(room.name))
            elif room.kind is not None and room.kind in classes:
                out.append(classes.index(room.kind))
            else:
                out.append(-1)
        return np.array(out, dtype=np.int64)

    def update_place(self, estimate: PlaceEstimate, classes: tuple[str, ...]) -> bool:
        """Weigh the particles by the room CNN's probabilities for one frame (a filtered
        estimate's own frame probabilities are used, not its filtered belief: this filter is
        the one that integrates them over time); returns whether it was taken."""
        probs = np.asarray(estimate.frame_probabilities or estimate.probabilities, dtype=np.float64)
        if probs.shape != (len(classes),) or not np.isfinite(probs).all():
            return False
        index = self.room_classes(classes)
        room = self.map.room_index(self.x, self.y)
        known = room >= 0
        cls = np.where(known, index[np.where(known, room, 0)], -1)
        floor = self.cfg.place_floor
        p = np.where(cls >= 0, np.maximum(probs[np.maximum(cls, 0)], floor), 1.0 / len(classes))
        self._weigh(p ** self.cfg.place_weight, "place")
        self.places += 1
        return True

    def _weigh(self, likelihood: np.ndarray, kind: str | None = None) -> None:
        """Multiply the weights by ``likelihood``. For a sensor (``kind``), the data's mean
        likelihood under the belief is followed by a fast and a slow average: when the fast
        one falls under ``recover_ratio`` of the slow one, the data have stopped fitting the
        belief, and a share ``1 - fast / (recover_ratio slow)`` of the particles (at most
        ``recover_max``) is drawn afresh about the belief's mean (augmented MCL, Thrun, Burgard and Fox, table 8.3; drawn near the belief
        rather than over the whole map: the robot does not jump, its belief drifts off)."""
        w = self.w * likelihood
        total = float(w.sum())
        if not total > 0 or not math.isfinite(total):
            # every particle contradicts the data: forget the weights, redraw about the mean
            self._redraw(np.ones(self.n, bool))
            return
        self.w = w / total
        share = 0.0
        if kind is not None and self.cfg.recover_max > 0:
            fast, slow = self._averages.get(kind, (total, total))
            fast += self.cfg.recover_alpha_fast * (total - fast)
            slow += self.cfg.recover_alpha_slow * (total - slow)
            self._averages[kind] = (fast, slow)
            if slow > 0:
                share = min(self.cfg.recover_max, max(0.0, 1.0 - fast / (self.cfg.recover_ratio * slow)))
        if share > 0:
            self._redraw(self._rng.random(self.n) < share)
        elif self.ess() < self.cfg.resample_ess:
            self._resample()

    def _redraw(self, which: np.ndarray) -> None:
        """Draw the particles ``which`` afresh about the belief's mean (``recover_sigma_m``,
        ``recover_sigma_rad``; their drift about the belief's, a quarter of its prior's spread),
        then resample to even weights."""
        k = int(which.sum())
        if k == 0:
            return
        est, cfg, rng = self.estimate(), self.cfg, self._rng
        self.x[which] = est.x + rng.normal(0.0, cfg.recover_sigma_m, k)
        self.y[which] = est.y + rng.normal(0.0, cfg.recover_sigma_m, k)
        self.yaw[which] = est.yaw + rng.normal(0.0, cfg.recover_sigma_rad, k)
        self.drift[which] = est.drift_rad_m + rng.normal(0.0, cfg.drift_sigma_rad_m / 4, k)
        self.w[which] = 1.0 / self.n
        self.w = self.w / self.w.sum()
        self.redrawn += k
        self._resample()

    def ess(self) -> float:
        """The effective sample size over the particle count."""
        return float(1.0 / (self.n * np.square(self.w).sum()))

    def _resample(self) -> None:
        """Low-variance (systematic) resampling."""
        positions = (self._rng.random() + np.arange(self.n)) / self.n
        idx = np.searchsorted(np.cumsum(self.w), positions)
        idx = np.minimum(idx, self.n - 1)
        self.x, self.y, self.yaw, self.drift = self.x[idx], self.y[idx], self.yaw[idx], self.drift[idx]
        self.w = np.full(self.n, 1.0 / self.n)

    # -- the belief --------------------------------------------------------------------------
    def estimate(self, t: float | None = None) -> PoseEstimate:
        w = self.w
        mx, my = float(w @ self.x), float(w @ self.y)
        cs, sn = float(w @ np.cos(self.yaw)), float(w @ np.sin(self.yaw))
        yaw = math.atan2(sn, cs)
        dx, dy = self.x - mx, self.y - my
        cov = np.array([[w @ (dx * dx), w @ (dx * dy)], [w @ (dx * dy), w @ (dy * dy)]])
        sigma = float(math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov)[-1]))))
        resultant = min(1.0, math.hypot(cs, sn))
        sigma_yaw = math.sqrt(-2.0 * math.log(resultant)) if resultant > 0 else math.pi
        room = self.map.room_index(self.x, self.y)
        share = np.bincount(room + 1, weights=w, minlength=len(self.map.rooms) + 1)[1:]
        best = int(share.argmax())
        return PoseEstimate(
            t=(self.t or 0.0) if t is None else t, x=mx, y=my, yaw=yaw, sigma_m=sigma, sigma_yaw_rad=sigma_yaw,
            room=self.map.rooms[best].name if share[best] > 0 else None, room_probability=float(share[best]),
            ess=self.ess(), drift_rad_m=float(w @ self.drift), ranges=self.ranges, places=self.places,
            paths=self.paths, redrawn=self.redrawn,
        )
