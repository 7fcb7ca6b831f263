"""Global-nearest-neighbour tracking of the obstacles the objects task finds (paper 001).

A track is one obstacle on the floor: a constant-velocity Kalman filter with state
``(x, y, vx, vy)`` in a floor frame fixed to the world (right-handed, metres; the firmware's is
its dead reckoning with each turn measured on the floor's optical flow,
:mod:`robot.perception.flow`). Tracks are kept there and not in the robot frame so that the
robot's own motion is taken out before association: a crate stays put while the robot drives
past it, and a walker's velocity is its own.

One update takes a frame's :class:`~robot.perception.objects.Objects` and the robot's pose in
that frame at the frame's time:

1. every track is predicted to the frame's time (white-noise acceleration ``accel_m_s2``);
2. the measurements are the boxes the classifier calls an obstacle and that have a floor point
   and keep ``view_margin_px`` from the image's sides and bottom (a box nearer is most likely cut
   by the border, and its bottom-centre is not the obstacle's), less those that are a part of a
   larger box at the same place (:meth:`GnnTracker.measurements`):
   the mathematical solution nearer than ``geometry_below_m``, the MLP beyond (the geometry is
   the better of the two within a metre, docs/models.md). Each gets a covariance from the
   camera: the error along the view grows in proportion to the distance
   (``range_sigma_m + range_sigma_frac * d``, what the detector's boxes give along the drives),
   the error across it is ``bearing_sigma_rad`` of bearing;
3. a pair (track, measurement) is admitted when its squared Mahalanobis distance ``d2`` is under
   ``gate`` (chi-square with 2 degrees of freedom: 9.21 keeps 99 % of true pairs);
4. the global nearest neighbour: the one-to-one assignment of measurements to tracks with the
   least total cost ``d2 + ln det S`` over the admitted pairs
   (:func:`scipy.optimize.linear_sum_assignment`), so one box never feeds two tracks and
   two tracks never take one box, as a greedy nearest neighbour would let them;
5. assigned tracks take their measurement (the Kalman update); a measurement no track takes
   starts a tentative track; ``confirm_hits`` hits confirm it. A track is dropped when it is
   missed ``max_missed`` updates in a row while it should be in view (a tentative one at its
   first such miss), when it has not been seen for ``max_coast_s``, or when its position is
   no longer known to ``max_sigma_m``. Out of view (behind the robot, beside the field of view,
   nearer than the lowest image row, or within ``view_margin_px`` of the border, where its box
   would be cut and give no floor point) it coasts on its prediction.

A box with an optical-flow speed across the line of sight (``flow_across_m_s``,
:mod:`robot.perception.flow`) also updates its track's velocity across the line of sight (a
scalar Kalman update, deviation ``flow_sigma_m_s``, gated by ``flow_gate``).

A confirmed track is ``moving`` when its velocity across the line of sight, or along it, is
significantly over ``moving_speed_m_s`` or ``moving_along_m_s`` (:meth:`GnnTracker._moving`).

Nothing steers on the tracks: the stop rules stay with the sonar and the DCT/DWT detection.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from robot.config import TrackConfig
from robot.geometry import GroundPlane
from robot.perception.objects import Objects, SeenObject

Point = tuple[float, float]
Pose = tuple[float, float, float]

#: cost of a pair the gate refuses (the assignment never takes one)
_REFUSED = 1e9


@dataclass(frozen=True, slots=True)
class Track:
    """One tracked obstacle at the time of the :class:`Tracks` it is in. ``floor_m`` and
    ``velocity_m_s`` are in the robot frame of that time (x forward, y left): where the
    obstacle stands, and how it moves over the floor (its own motion, not the robot's)."""

    id: int
    #: the classifier's most frequent class over the track's measurements
    label: str
    floor_m: Point
    velocity_m_s: Point
    #: the position's standard deviation along its worst axis, metres
    sigma_m: float
    hits: int
    #: seconds since the track's first and last measurement
    age_s: float
    unseen_s: float
    confirmed: bool
    moving: bool


@dataclass(frozen=True, slots=True)
class Tracks:
    """The tracks after the update with the frame taken at ``t``; ``measurements`` is how many
    boxes it took, ``assigned`` how many of them went to a track that existed before it,
    ``pose`` the robot's pose (x, y, yaw) the frame was taken at, in the floor frame the
    tracks are kept in."""

    t: float
    items: tuple[Track, ...]
    measurements: int = 0
    assigned: int = 0
    pose: Pose = (0.0, 0.0, 0.0)

    @property
    def confirmed(self) -> tuple[Track, ...]:
        return tuple(track for track in self.items if track.confirmed)


@dataclass(slots=True)
class _State:
    id: int
    x: np.ndarray  # (4,) x, y, vx, vy in the tracks' floor frame
    p: np.ndarray  # (4, 4)
    born_t: float
    seen_t: float
    hits: int = 1
    missed: int = 0
    labels: Counter[str] = field(default_factory=Counter)


def _area(box: tuple[float, float, float, float]) -> float:
    return max(0.0, box[2] - box[0]) * max(0.0, box[3] - box[1])


def _inside(part: tuple[float, float, float, float], whole: tuple[float, float, float, float]) -> float:
    """The share of ``part``'s area that lies inside ``whole``."""
    w = min(part[2], whole[2]) - max(part[0], whole[0])
    h = min(part[3], whole[3]) - max(part[1], whole[1])
    area = _area(part)
    return max(0.0, w) * max(0.0, h) / area if area > 0 else 0.0


#: the measurement matrix of a floor point: the state's position
_POSITION = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


def _kalman_update(track: _State, h: np.ndarray, z: np.ndarray, r: np.ndarray, *, gate: float | None = None) -> None:
    """The Kalman update of ``track`` by the measurement ``z`` = ``h`` x with covariance ``r``
    (Joseph form: the covariance stays symmetric and positive definite); skipped when ``gate``
    is given and the innovation's squared Mahalanobis distance is over it."""
    nu = z - h @ track.x
    s = h @ track.p @ h.T + r
    s_inv = np.linalg.inv(s)
    if gate is not None and float(nu @ s_inv @ nu) > gate:
        return
    gain = track.p @ h.T @ s_inv
    track.x = track.x + gain @ nu
    keep = np.eye(4) - gain @ h
    track.p = keep @ track.p @ keep.T + gain @ r @ gain.T


def _position_sigma(track: _State) -> float:
    """The position's standard deviation along its worst axis."""
    return math.sqrt(float(np.linalg.eigvalsh(track.p[:2, :2])[-1]))


def _left_of(point: Point, camera_x_m: float) -> np.ndarray:
    """Unit vector square to the line of sight from the camera to ``point``, to its left."""
    dx, dy = point[0] - camera_x_m, point[1]
    norm = math.hypot(dx, dy) or 1.0
    return np.array([-dy / norm, dx / norm])


def _rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


class GnnTracker:
    """Tracks obstacles across frames (see the module's docstring). Not thread-safe: the
    firmware updates it inside the objects job, which runs one at a time."""

    def __init__(self, ground: GroundPlane, params: TrackConfig | None = None) -> None:
        self.ground = ground
        self.params = params or TrackConfig()
        self._tracks: list[_State] = []
        self._next_id = 1
        self._t: float | None = None

    def reset(self) -> None:
        """Forget every track (the floor frame they are kept in was restarted)."""
        self._tracks.clear()
        self._t = None

    # -- the measurement model ---------------------------------------------------------------
    def choose_point(self, item: SeenObject) -> Point | None:
        """The floor point a box is measured at: the mathematical solution within
        ``geometry_below_m``, the MLP beyond; ``None`` without one (a box cut by the border)."""
        geometric, mlp = item.floor_geometric_m, item.floor_m
        if geometric is not None and (mlp is None or geometric[0] < self.params.geometry_below_m):
            return geometric
        return mlp

    def measurements(self, objects: Objects) -> list[tuple[SeenObject, Point]]:
        """The boxes of a frame the tracker takes, with their floor points (robot frame): those
        the classifier calls an obstacle, with a floor point, ``view_margin_px`` or more inside
        the image's sides and bottom, less the boxes that are a part of a larger one. The
        detector may box a chair whole and one of its sides apart: a box lying for ``part_of``
        or more of its area inside a larger one, whose floor point is within the gate of the
        larger one's, is that part, and one obstacle gives one measurement (the association
        assumes it)."""
        cam, m = self.ground.camera, self.params.view_margin_px
        candidates = [(item, point) for item in objects.items
                      if item.is_obstacle and item.bbox[0] >= m and item.bbox[2] <= cam.width_px - m
                      and item.bbox[3] <= cam.height_px - m
                      for point in [self.choose_point(item)] if point is not None]
        candidates.sort(key=lambda c: -_area(c[0].bbox))
        kept: list[tuple[SeenObject, Point]] = []
        for item, point in candidates:
            if not any(_inside(item.bbox, whole.bbox) >= self.params.part_of and self._close(point, at)
                       for whole, at in kept):
                kept.append((item, point))
        return kept

    def _close(self, a: Point, b: Point) -> bool:
        s = self.measurement_covariance(a) + self.measurement_covariance(b)
        nu = np.subtract(a, b)
        return float(nu @ np.linalg.solve(s, nu)) <= self.params.gate

    def measurement_covariance(self, point: Point) -> np.ndarray:
        """2x2 covariance, robot frame, of a floor point measured at ``point``: along the line
        of sight ``range_sigma_m + range_sigma_frac * d``, across it ``d * bearing_sigma_rad``
        (``d`` from the camera)."""
        p = self.params
        dx, dy = point[0] - self.ground.x_offset_m, point[1]
        d = max(math.hypot(dx, dy), 1e-3)
        along = p.range_sigma_m + p.range_sigma_frac * d
        across = max(d * p.bearing_sigma_rad, 1e-3)
        rot = _rotation(math.atan2(dy, dx))
        return rot @ np.diag([along * along, across * across]) @ rot.T

    def in_view(self, point: Point) -> bool:
        """Whether a floor point of the robot frame shows in the image with room for its box:
        ahead of the camera, ``view_margin_px`` inside the sides and above the bottom row."""
        pixel = self.ground.point_to_pixel(point[0], point[1])
        if pixel is None:
            return False
        cam = self.ground.camera
        u, v = pixel
        m = self.params.view_margin_px
        return m <= u < cam.width_px - m and 0.0 <= v < cam.height_px - m

    # -- one update --------------------------------------------------------------------------
    def update(self, objects: Objects, pose: Pose) -> Tracks:
        """Take a frame's objects, seen with the robot at ``pose`` (x, y, yaw) of the floor frame
        the tracks are kept in (the firmware's: its dead reckoning with the turns measured on
        the floor), and return the tracks at the frame's time."""
        t = objects.t
        p = self.params
        if self._t is not None and t < self._t:
            raise ValueError(f"GnnTracker.update: objects at t={t} precede the last update at t={self._t}")
        rot = _rotation(pose[2])
        origin = np.array(pose[:2])
        self._predict(t)
        self._t = t
        points, covs, labels = [], [], []
        flows: list[tuple[np.ndarray, float] | None] = []
        for item, point in self.measurements(objects):
            points.append(origin + rot @ np.asarray(point))
            covs.append(rot @ self.measurement_covariance(point) @ rot.T)
            labels.append(item.label)
            flows.append(None if item.flow_across_m_s is None else (rot @ _left_of(point, self.ground.x_offset_m),
                                                                      item.flow_across_m_s))
        assigned = self._associate(points, covs, labels, flows, t)
        # missed tracks: only those that should have been seen count a miss
        inverse = rot.T
        kept: list[_State] = []
        for track in self._tracks:
            if track.seen_t == t:
                kept.append(track)
                continue
            local = inverse @ (track.x[:2] - origin)
            if self.in_view((float(local[0]), float(local[1]))):
                track.missed += 1
            tentative = track.hits < p.confirm_hits
            if (tentative and track.missed > 0) or track.missed >= p.max_missed \
                    or t - track.seen_t > p.max_coast_s or _position_sigma(track) > p.max_sigma_m:
                continue
            kept.append(track)
        self._tracks = kept
        return Tracks(t, tuple(self._public(track, t, origin, inverse) for track in kept),
                      measurements=len(points), assigned=assigned, pose=(float(pose[0]), float(pose[1]), float(pose[2])))

    def _predict(self, t: float) -> None:
        if self._t is None or t == self._t:
            return
        dt = t - self._t
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q1 = self.params.accel_m_s2 ** 2 * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        q = np.zeros((4, 4))
        q[np.ix_([0, 2], [0, 2])] = q1
        q[np.ix_([1, 3], [1, 3])] = q1
        for track in self._tracks:
            track.x = f @ track.x
            track.p = f @ track.p @ f.T + q

    def _associate(self, points: list[np.ndarray], covs: list[np.ndarray], labels: list[str],
                   flows: list[tuple[np.ndarray, float] | None], t: float) -> int:
        p = self.params
        tracks = self._tracks
        taken: dict[int, int] = {}
        if tracks and points:
            # every pair at once: innovation covariance S = P + R, d2 = nu' S^-1 nu (2x2 inverse)
            centres = np.array([track.x[:2] for track in tracks])
            spreads = np.array([track.p[:2, :2] for track in tracks])
            s = spreads[:, None] + np.asarray(covs)[None]
            nu = np.asarray(points)[None] - centres[:, None]
            det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
            d2 = (s[..., 1, 1] * nu[..., 0] ** 2 - (s[..., 0, 1] + s[..., 1, 0]) * nu[..., 0] * nu[..., 1]
                  + s[..., 0, 0] * nu[..., 1] ** 2) / det
            cost = np.where(d2 <= p.gate, d2 + np.log(det), _REFUSED)
            rows, cols = linear_sum_assignment(cost)
            taken = {int(j): int(i) for i, j in zip(rows, cols, strict=True) if cost[i, j] < _REFUSED}
        for j, (z, r, label, flow) in enumerate(zip(points, covs, labels, flows, strict=True)):
            i = taken.get(j)
            if i is None:
                v0 = p.initial_speed_sigma_m_s ** 2
                state = _State(self._next_id, np.array([z[0], z[1], 0.0, 0.0]),
                               np.diag([r[0, 0], r[1, 1], v0, v0]), born_t=t, seen_t=t)
                state.p[:2, :2] = r
                state.labels[label] += 1
                self._next_id += 1
                tracks.append(state)
            else:
                state = tracks[i]
                _kalman_update(state, _POSITION, z, r)
                state.hits += 1
                state.missed = 0
                state.seen_t = t
                state.labels[label] += 1
            if flow is not None and p.flow_sigma_m_s > 0:
                # the flow's speed across the line of sight (``left``, a unit vector of the
                # tracks' floor frame), a scalar measurement of the velocity; one the track
                # cannot have (the corners were on something else) is not taken
                left, speed = flow
                _kalman_update(state, np.array([[0.0, 0.0, left[0], left[1]]]), np.array([speed]),
                               np.array([[p.flow_sigma_m_s ** 2]]), gate=p.flow_gate)
        return len(taken)

    def _public(self, track: _State, t: float, origin: np.ndarray, inverse: np.ndarray) -> Track:
        p = self.params
        position = inverse @ (track.x[:2] - origin)
        velocity = inverse @ track.x[2:]
        confirmed = track.hits >= p.confirm_hits
        return Track(
            id=track.id,
            label=track.labels.most_common(1)[0][0],
            floor_m=(float(position[0]), float(position[1])),
            velocity_m_s=(float(velocity[0]), float(velocity[1])),
            sigma_m=_position_sigma(track),
            hits=track.hits,
            age_s=t - track.born_t,
            unseen_s=t - track.seen_t,
            confirmed=confirmed,
            moving=confirmed and self._moving(track, origin),
        )

    def _moving(self, track: _State, origin: np.ndarray) -> bool:
        """Whether the track's velocity says it moves: across the line of sight faster than
        ``moving_speed_m_s``, or along it faster than ``moving_along_m_s``, each significantly
        (the component's squared distance from 0 over ``moving_gate``). Along the line of sight
        the velocity comes from the floor points alone, whose error drifts as the range closes
        (the detector's box bottom): a standing obstacle seems to approach or recede."""
        p = self.params
        sight = track.x[:2] - origin
        norm = float(np.hypot(*sight))
        if norm < 1e-6:
            return False
        sight /= norm
        for axis, least in ((np.array([-sight[1], sight[0]]), p.moving_speed_m_s), (sight, p.moving_along_m_s)):
            v = float(axis @ track.x[2:])
            var = float(axis @ track.p[2:, 2:] @ axis)
            if abs(v) > least and v * v > p.moving_gate * var:
                return True
        return False
