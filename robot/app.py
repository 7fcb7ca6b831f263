"""The firmware: drivers, perception, safety and control wired into the control loop's tasks.

Tasks (rates from ``[loop]``):

``camera``   takes the newest frame the driver delivered and publishes it
``sonar``    pings, publishes the reading, and applies the range rules at once (fast stop)
``path``     finds the tape in the newest frame (compute pool)
``detect``   obstacle detection on every frame (compute pool), with the U-Net's obstacle class
             as its appearance cue; the U-Net runs once per frame for both (``segment`` job)
``place``    the room CNN (``[models] place = "on"``), ``objects`` the detector, classifier,
             position MLP and tracker (``[models] objects = "on"``), ``localize`` the Monte
             Carlo localization on the map (``[localize] enabled``); nothing steers on them
``control``  safety verdict, arbiter, wheel duties to the motors (critical)
``watchdog`` checks the loop's own health (critical); the systemd watchdog is fed from here

Every exit path stops the motors (:meth:`Firmware.stop_motors` is an exit callback of the
loop, and the motors' own ``close`` stops them again).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from drivers.base import Camera, Motors, RangeSensor
from drivers.errors import MotorLinkLost
from drivers.types import Range, RangeState, WheelCommand
from robot.config import Config
from robot.control import Arbiter, PathTracker, wheel_duties
from robot.geometry import GroundPlane, PinholeCamera
from robot.loop import ControlLoop, PeriodicTask, Runtime, Tick
from robot.perception.motion import Odometry, PlanarMotion, compose
from robot.perception.obstacles import ObstacleDetector
from robot.perception.path import ColourPathFollower, frame_is_dark
from robot.perception.ranging import fuse_range
from robot.perception.segment import APPEARANCE_CUE, Segmentation, Segmenter, SegmentPathFollower
from robot.record import NullRecorder, Recorder
from robot.safety import Safety, TaskHealth
from robot.state import Board, Command, SafetyVerdict

if TYPE_CHECKING:
    from pathlib import Path

    from robot.perception.flow import BoxFlow
    from robot.perception.localize import FloorMap, MonteCarloLocalizer
    from robot.perception.objects import ObjectFinder, Objects
    from robot.perception.place import PlaceClassifier, RoomFilter
    from robot.perception.tracking import GnnTracker, Tracks
    from robot.state import Frame

log = logging.getLogger(__name__)

#: tasks whose output the selector depends on: their death or stall stops the robot
FEEDS_SELECTOR = ("camera", "sonar", "path", "detect")


def ground_plane(cfg: Config) -> GroundPlane:
    """The floor geometry of the configured camera: the calibrated intrinsics of
    ``[robot] intrinsics_file`` scaled to the stream's size when it is set (errors name the
    file), else an ideal camera from the fields of view."""
    from robot.errors import ConfigError

    r = cfg.robot
    if r.intrinsics_file:
        try:
            camera = PinholeCamera.from_file(r.intrinsics_file, r.camera_width_px, r.camera_height_px)
        except ConfigError as exc:
            raise ConfigError(f"`[robot] intrinsics_file`: {exc}") from None
    else:
        camera = PinholeCamera.from_fov(r.camera_width_px, r.camera_height_px, r.camera_hfov_deg, r.camera_vfov_deg)
    return GroundPlane(camera, r.camera_height_m, r.camera_pitch_deg, r.camera_x_m)


def path_follower(cfg: Config, ground: GroundPlane) -> ColourPathFollower:
    """The path follower ``[models] path_follower`` names: the U-Net (``segment``, a missing or
    mis-shaped model stops start-up naming the file) or the colour-threshold baseline."""
    kwargs = {"lookahead_m": cfg.control.lookahead_m, "black_luma": cfg.safety.black_frame_luma}
    if cfg.models.path_follower == "segment":
        from robot.inference import OnnxModel, model_path

        model = OnnxModel(model_path(cfg, "segment"), threads=cfg.models.threads)
        return SegmentPathFollower(cfg.path, ground, model, **kwargs)
    return ColourPathFollower(cfg.path, ground, **kwargs)


def segmenter(cfg: Config, follower: ColourPathFollower) -> tuple[Segmenter | None, int | None]:
    """The segmentation network shared by the path follower and the obstacle detector, and
    the index of its obstacle class when ``[detect] appearance = "segment"`` (a model without
    one stops start-up naming the file and its classes)."""
    net = follower.segmenter if isinstance(follower, SegmentPathFollower) else None
    if cfg.detect.appearance != "segment":
        return net, None
    if net is None:
        from robot.inference import OnnxModel, model_path

        net = Segmenter(OnnxModel(model_path(cfg, "segment"), threads=cfg.models.threads))
    return net, net.require_obstacle_class(APPEARANCE_CUE)


def place_classifier(cfg: Config) -> PlaceClassifier | None:
    """The room classifier when ``[models] place = "on"`` (a missing or mis-shaped model stops
    start-up naming the file), else ``None``."""
    if cfg.models.place != "on":
        return None
    from robot.inference import OnnxModel, model_path
    from robot.perception.place import PlaceClassifier

    return PlaceClassifier(OnnxModel(model_path(cfg, "place"), threads=cfg.models.threads))


def object_finder(cfg: Config, ground: GroundPlane, *, position: Path | None = None) -> ObjectFinder | None:
    """The detector, classifier and position MLP (``position``, default the configured one)
    when ``[models] objects = "on"`` (a missing or mis-shaped model stops start-up naming the
    file), else ``None``."""
    if cfg.models.objects != "on":
        return None
    from robot.inference import OnnxModel, model_path
    from robot.perception.classify import ObstacleClassifier
    from robot.perception.detector import Detector
    from robot.perception.objects import ObjectFinder
    from robot.perception.position import PositionModel

    threads = cfg.models.threads
    return ObjectFinder(
        Detector.load(model_path(cfg, "detector"), threads=threads),
        ObstacleClassifier(OnnxModel(model_path(cfg, "classifier"), threads=threads)),
        PositionModel.load(position if position is not None else model_path(cfg, "position"), threads=threads),
        ground,
    )


def localizer(cfg: Config, floor_map: FloorMap | None = None) -> MonteCarloLocalizer | None:
    """The Monte Carlo localization when ``[localize] enabled``, on ``floor_map`` or else the map
    ``[localize] map`` names (a world name or TOML file; errors name the key and the file),
    else ``None``."""
    lc = cfg.localize
    if not lc.enabled:
        return None
    from robot.errors import ConfigError
    from robot.perception.localize import FloorMap, MonteCarloLocalizer

    if floor_map is None:
        if not lc.map:
            raise ConfigError("`[localize] map` must name the map (a world name or a world TOML file) when "
                              "`[localize] enabled = true`; got \"\"")
        from drivers.sim.world import WorldError

        try:
            floor_map = FloorMap.load(lc.map, static_obstacles=lc.static_obstacles)
        except WorldError as exc:
            raise ConfigError(f"`[localize] map`: {exc}") from None
    loc = MonteCarloLocalizer(floor_map, lc, sonar_x_m=cfg.robot.sonar_x_m)
    # the first cast compiles the ray kernel, or loads it from Numba's cache: at start-up, not
    # in the first step (a fifth of a second here, seconds at a Pi's speed in the simulation)
    loc.expected_ranges()
    return loc


class Firmware:
    def __init__(
        self,
        cfg: Config,
        *,
        camera: Camera,
        sonar: RangeSensor,
        motors: Motors,
        runtime: Runtime,
        recorder: Recorder | None = None,
        watchdog_hook: Callable[[], None] | None = None,
        floor_map: FloorMap | None = None,
    ) -> None:
        self.cfg = cfg
        self.camera = camera
        self.sonar = sonar
        self.motors = motors
        self.runtime = runtime
        self.recorder = recorder or NullRecorder()
        self.watchdog_hook = watchdog_hook
        self.board = Board()
        self.safety = Safety(cfg.safety, cfg.loop, cfg.control, confirm_frames=cfg.detect.confirm_frames)
        self.tracker = PathTracker(cfg.control)
        self.arbiter = Arbiter(cfg.control)
        ground = ground_plane(cfg)
        self.follower = path_follower(cfg, ground)
        self.segmenter, self._obstacle_class = segmenter(cfg, self.follower)
        #: the newest frame's segmentation job, shared by the path and detect tasks
        self._segment_job: tuple[int, asyncio.Future[Segmentation]] | None = None
        self.place = place_classifier(cfg)
        self.place_filter: RoomFilter | None = None
        if self.place is not None:
            from robot.perception.place import RoomFilter

            self.place_filter = RoomFilter(self.place.classes, cfg.models.place_dwell_s)
        self.objects = object_finder(cfg, ground)
        self.object_tracker: GnnTracker | None = None
        self.box_flow: BoxFlow | None = None
        self._objects_previous: Frame | None = None
        #: the pose the tracker keeps its tracks against: the dead reckoning's motions chained,
        #: their turns measured on the floor
        self._track_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        if self.objects is not None:
            from robot.perception.flow import BoxFlow
            from robot.perception.tracking import GnnTracker

            self.object_tracker = GnnTracker(ground, cfg.track)
            self.box_flow = BoxFlow(ground)
        self.detector = ObstacleDetector(
            cfg.detect, ground, sonar_x_m=cfg.robot.sonar_x_m, half_width_m=cfg.robot.half_width_m
        )
        self.odometry = Odometry(lag_s=cfg.robot.motor_lag_s)
        #: the Monte Carlo localization (``[localize] enabled``; ``floor_map``, default the
        #: configured map) and the time it has moved its particles to
        self.localizer = localizer(cfg, floor_map)
        self._localize_t: float | None = None
        #: the time of the newest sonar reading, path estimate and room frame it has taken
        self._localize_seen: dict[str, float] = {}
        self._last_detect: tuple[int, float] | None = None
        self.motor_link_ok = True
        #: False holds the motors at zero whatever is proposed (the service between drives)
        self.motors_enabled = True
        #: follow the tape (True) or take only the operator's commands (tele-operation)
        self.autonomous = True
        #: the operator's latest command (tele-operation); the service expires it (dead-man)
        self.operator: Command | None = None
        #: forward speed limit of the current drive, m/s (``None``: the config's cruise speed)
        self.speed_limit_m_s: float | None = None
        self.stop_events: list[tuple[float, str]] = []
        self._stopped_reason: str | None = None
        self._last_frame_seq = -1
        self._last_path_seq = -1
        self._last_place_seq = -1
        self._last_objects_seq = -1
        self._last_control_t: float | None = None
        lp = cfg.loop
        sonar_period = max(1.0 / lp.sonar_hz, sonar.min_period_s)
        #: longest wait for one ping's reading (an HC-SR04 answers within ~40 ms)
        self._sonar_timeout_s = 4 * sonar_period
        self.tasks = [
            PeriodicTask("camera", 1.0 / lp.camera_hz, self._camera_step, phase_s=0.002),
            PeriodicTask("sonar", sonar_period, self._sonar_step, phase_s=0.0),
            PeriodicTask("path", 1.0 / lp.path_hz, self._path_step, phase_s=0.004),
            PeriodicTask("detect", 1.0 / lp.detect_hz, self._detect_step, phase_s=0.003),
            PeriodicTask("control", 1.0 / lp.control_hz, self._control_step, phase_s=0.008, critical=True),
            PeriodicTask("watchdog", 1.0 / lp.watchdog_hz, self._watchdog_step, phase_s=0.011, critical=True),
        ]
        if self.place is not None:
            self.tasks.append(PeriodicTask("place", 1.0 / lp.place_hz, self._place_step, phase_s=0.013))
        if self.objects is not None:
            self.tasks.append(PeriodicTask("objects", 1.0 / lp.objects_hz, self._objects_step, phase_s=0.017))
        if self.localizer is not None:
            self.tasks.append(PeriodicTask("localize", 1.0 / lp.localize_hz, self._localize_step, phase_s=0.019))
        self.loop = ControlLoop(runtime, self.tasks, on_start=[self.camera.start], on_exit=[self.stop_motors])

    def warm_up_models(self) -> float:
        """Warm every onnxruntime session the firmware runs (the U-Net, the place classifier,
        the object models), so the first frames of the first drive are not the slow ones;
        returns the seconds."""
        models = [net.model for net in (self.segmenter, self.place) if net is not None]
        if self.objects is not None:
            models += self.objects.models
        return sum(model.warm_up() for model in models)

    # -- tasks --------------------------------------------------------------------------------
    async def _camera_step(self, tick: Tick) -> None:
        frame = self.camera.latest()
        now = self.runtime.now()
        if frame is None or frame.seq == self._last_frame_seq:
            if self.board.frame is not None:
                tick.input_age("frame", now - self.board.frame.t)
            return
        self._last_frame_seq = frame.seq
        self.board.frame = frame
        tick.input_age("frame", now - frame.t)
        self.recorder.write("frame", frame.t, frame)

    async def _sonar_step(self, tick: Tick) -> None:
        try:
            async with asyncio.timeout(self._sonar_timeout_s):
                reading: Range = await self.runtime.io(self.sonar.measure())
        except TimeoutError:
            # a driver call that hangs must not hang the task: the reading is a failure
            log.warning("sonar: no reading within %.3f s", self._sonar_timeout_s)
            reading = Range(self.runtime.now(), RangeState.FAILED)
        now = self.runtime.now()
        board = self.board
        board.range = reading
        if reading.state is RangeState.VALID:
            board.last_valid_range = reading
            board.last_valid_odometry_m = board.odometry_m
        tick.input_age("range", now - reading.t)
        self.recorder.write("range", reading.t, reading)
        self._fuse()
        # the fast path: an obstacle stops the motors now, not at the next control tick
        reasons = self.safety.range_reasons(now, board)
        if reasons and self.board.wheels is not None and not self.board.wheels.is_stop:
            self._emergency_stop(now, reasons[0])

    async def _path_step(self, tick: Tick) -> None:
        frame = self.board.frame
        if frame is None or frame.seq == self._last_path_seq:
            return
        self._last_path_seq = frame.seq
        follower = self.follower
        # the U-Net's frame is shared with the detect task; a dark frame is not worth a run
        # (the follower reports it as frame_ok=False without looking at a mask)
        if isinstance(follower, SegmentPathFollower) and not frame_is_dark(frame, follower.black_luma):
            segmentation = await self._segmentation(frame)
            estimate = await self.runtime.compute("path", follower.estimate_segmented, frame, segmentation)
        else:
            estimate = await self.runtime.compute("path", follower.estimate, frame)
        now = self.runtime.now()
        self.board.path = estimate
        tick.input_age("frame", now - frame.t)
        self.recorder.write("path", estimate.t, estimate)

    async def _place_step(self, tick: Tick) -> None:
        frame = self.board.frame
        if self.place is None or frame is None or frame.seq == self._last_place_seq:
            return
        self._last_place_seq = frame.seq
        estimate = await self.runtime.compute("place", self.place.classify, frame)
        if self.place_filter is not None:
            estimate = self.place_filter.update(estimate)
        self.board.place = estimate
        tick.input_age("frame", self.runtime.now() - frame.t)
        self.recorder.write("place", estimate.t, estimate)

    async def _objects_step(self, tick: Tick) -> None:
        frame = self.board.frame
        if self.objects is None or frame is None or frame.seq == self._last_objects_seq:
            return
        self._last_objects_seq = frame.seq
        # the job chains the dead reckoning's motion since the task's previous frame; where
        # there is none, the tracks start again at the dead-reckoned pose of this one
        previous = self._objects_previous
        motion = None if previous is None else self.odometry.motion_between(previous.t, frame.t)
        pose = self.odometry.pose_at(frame.t) or self.odometry.pose
        found, tracks = await self.runtime.compute("objects", self._find_and_track, frame, pose, previous, motion)
        self._objects_previous = None if frame_is_dark(frame, self.cfg.safety.black_frame_luma) else frame
        self.board.objects = found
        self.board.tracks = tracks
        tick.input_age("frame", self.runtime.now() - frame.t)
        self.recorder.write("objects", found.t, found)
        self.recorder.write("tracks", found.t, tracks)

    def _find_and_track(self, frame: Frame, pose: tuple[float, float, float], previous: Frame | None,
                        motion: PlanarMotion | None) -> tuple[Objects, Tracks]:
        """The objects job, in the compute pool: the three models on the frame, the optical
        flow of their boxes since ``previous``, then the tracker (only this job touches it and
        its pose, and the task awaits one job before the next). The tracker's pose chains the
        motions between the task's frames, each turn measured on the floor where it can be:
        the dead reckoning's turns drift (an untrimmed motor pair), and a drift turns every
        standing track into a walker."""
        assert self.objects is not None and self.object_tracker is not None and self.box_flow is not None
        found = self.objects.find(frame)
        if previous is None or motion is None:
            # no motion to chain from: the tracks start again at the dead-reckoned pose
            self.object_tracker.reset()
            self._track_pose = pose
        else:
            # the boxes' flow, and the turn since the previous frame as the floor shows it
            # (else as dead-reckoned)
            found, flow = self.box_flow.annotate(found, previous, frame, motion, self.object_tracker.choose_point)
            self._track_pose = compose(self._track_pose, flow.motion)
        return found, self.object_tracker.update(found, self._track_pose)

    async def _localize_step(self, tick: Tick) -> None:
        """Move the particles to the newest sonar reading (else to now) by the dead reckoning's
        motion since the last step, weigh them by that reading, the path follower's newest
        estimate and the room CNN's newest frame (each only if the step has not had it), and
        publish the belief. The motion is looked up here, on the loop thread that advances the
        odometry; the job only touches the particles."""
        assert self.localizer is not None
        board, now = self.board, self.runtime.now()
        seen = self._localize_seen

        def fresh(name: str, value: Any) -> Any:
            if value is None or value.t <= seen.get(name, -math.inf):
                return None
            seen[name] = value.t
            return value

        reading, path, place = fresh("range", board.range), fresh("path", board.path), fresh("place", board.place)
        if reading is not None and self._sonar_sees_an_obstacle(now, reading):
            reading = None  # an obstacle the camera sees where the sonar echoes: not the map's
        last = self._localize_t
        t = reading.t if reading is not None and (last is None or reading.t >= last) else now
        start = self.odometry.start_t
        if last is None or t <= last or start is None or t <= start:
            motion: PlanarMotion | None = PlanarMotion(0.0, 0.0, 0.0)
        else:
            # before the first command the robot stood still: the motion counts from then
            motion = self.odometry.motion_between(max(last, start), t)
        self._localize_t = t
        classes = self.place.classes if self.place is not None else ()
        # the job touches only the particles, and the task awaits one job before the next
        estimate = await self.runtime.compute("localize", self.localizer.step, t, motion, reading, path, place, classes)
        board.pose = estimate
        if reading is not None:
            tick.input_age("range", now - reading.t)
        self.recorder.write("localize", estimate.t, estimate)

    def _sonar_sees_an_obstacle(self, now: float, reading: Range) -> bool:
        """Whether the camera's confirmed obstacle ahead is where ``reading`` echoes (within 3
        sigma of each, and ``[localize] camera_gate_m``): the sonar then hears the obstacle,
        which may be a person standing or a chair moved, and the localization leaves the
        reading out (``[localize] skip_camera_obstacles``)."""
        if not self.cfg.localize.skip_camera_obstacles or reading.state is not RangeState.VALID or reading.range_m is None:
            return False
        camera = self.safety.fresh_camera(now, self.board)
        if camera is None:
            return False
        camera_m, _t, sigma = camera
        return abs(camera_m - reading.range_m) <= 3.0 * math.hypot(sigma, reading.sigma_m) + self.cfg.localize.camera_gate_m

    async def _detect_step(self, tick: Tick) -> None:
        frame = self.board.frame
        if frame is None or (self._last_detect is not None and frame.seq == self._last_detect[0]):
            return
        previous = self._last_detect
        self._last_detect = (frame.seq, frame.t)
        if frame_is_dark(frame, self.cfg.safety.black_frame_luma):
            # no picture: nothing to compare, and the next picture starts a fresh reference
            # (the frame_invalid rule stops the robot meanwhile)
            self.detector.reset()
            self.board.obstacles = None
            return
        motion = None
        if previous is not None and self.odometry.moving_between(
            frame.t - 0.5, frame.t, speed_m_s=self.cfg.detect.still_speed_m_s
        ):
            motion = self.odometry.motion_between(previous[1], frame.t)
            if motion is None:
                self.detector.reset()
                return
        segmentation = await self._segmentation(frame) if self._obstacle_class is not None else None
        obstacles = await self.runtime.compute("detect", self._detect_frame, frame, motion, segmentation)
        now = self.runtime.now()
        self.board.obstacles = obstacles
        tick.input_age("frame", now - frame.t)
        self.recorder.write("obstacles", obstacles.t, obstacles)
        self._fuse()
        reasons = self.safety.range_reasons(now, self.board)
        if reasons and self.board.wheels is not None and not self.board.wheels.is_stop:
            self._emergency_stop(now, reasons[0])

    def _detect_frame(self, frame, motion, segmentation):  # type: ignore[no-untyped-def]
        import numpy as np

        appearance = None
        if segmentation is not None and self._obstacle_class is not None:
            appearance = segmentation.mask(self._obstacle_class)
        return self.detector.process(frame.t, frame.gray.astype(np.float32), motion, appearance)

    async def _segmentation(self, frame: Frame) -> Segmentation:
        """This frame's segmentation: one ``segment`` job per frame, whichever task asks first."""
        assert self.segmenter is not None
        job = self._segment_job
        if job is None or job[0] != frame.seq:
            job = (frame.seq, asyncio.ensure_future(self.runtime.compute("segment", self.segmenter.segment, frame)))
            self._segment_job = job
        # shielded: a task cancelled while waiting does not cancel the job the other one awaits
        return await asyncio.shield(job[1])

    def _fuse(self) -> None:
        """Eq 14: the sonar reading with the camera's nearest obstacle ahead."""
        reading = self.board.range
        if reading is None:
            return
        camera_m = camera_t = None
        sigma = 0.0
        confirmed = self.safety.confirmed_camera(self.board)
        if confirmed is not None:
            camera_m, camera_t, sigma = confirmed
        self.board.fused = fuse_range(
            reading, camera_m, sigma, camera_t, max_camera_age_s=self.safety.frame_stale_s
        )
        self.recorder.write("fused", self.board.fused.t, self.board.fused)

    async def _control_step(self, tick: Tick) -> None:
        now = self.runtime.now()
        board = self.board
        if self._last_control_t is not None and board.command is not None:
            board.odometry_m += abs(board.command.linear_m_s) * (now - self._last_control_t)
        self._last_control_t = now
        verdict = self.safety.check(now, board, self._feeding_health(), self.motor_link_ok)
        board.verdict = verdict
        self.recorder.write("verdict", now, verdict)
        path_command = self.tracker.propose(now, board.path) if self.autonomous else None
        command = self.arbiter.decide(now, verdict, path=path_command, operator=self.operator)
        if not self.autonomous and self.operator is None and command.source != "safety":
            command = Command(now, 0.0, 0.0, "idle", "no_operator")
        if not self.motors_enabled and not command.is_stop:
            command = Command(now, 0.0, 0.0, "idle", "held")
        limit = self.speed_limit_m_s
        if limit is not None and abs(command.linear_m_s) > limit:
            scale = limit / abs(command.linear_m_s)
            command = Command(
                now, command.linear_m_s * scale, command.angular_rad_s * scale, command.source, command.reason, command.input_t
            )
        for name in ("range", "frame", "path"):
            value = getattr(board, name)
            if value is not None:
                tick.input_age(name, now - value.t)
        self._apply(command)

    async def _watchdog_step(self, tick: Tick) -> None:
        if self.watchdog_hook is not None:
            self.watchdog_hook()

    # -- outputs ------------------------------------------------------------------------------
    def _feeding_health(self) -> list[TaskHealth]:
        start = self.loop.start_time or 0.0
        return [
            TaskHealth(t.name, t.alive, t.period_s, t.last_step_end, start)
            for t in self.tasks
            if t.name in FEEDS_SELECTOR
        ]

    def _note_stop(self, t: float, command: Command) -> None:
        """Count stop episodes: one per transition from moving to stopped, named by the reason
        the arbiter gave when it began (``source:reason``)."""
        if command.is_stop:
            if self._stopped_reason is None:
                self._stopped_reason = f"{command.source}:{command.reason}"
                self.stop_events.append((t, self._stopped_reason))
        else:
            self._stopped_reason = None

    def _apply(self, command: Command) -> None:
        board = self.board
        board.command = command
        self.odometry.advance(command.t, command.linear_m_s, command.angular_rad_s)
        self._note_stop(command.t, command)
        left, right = wheel_duties(command.linear_m_s, command.angular_rad_s, self.cfg.robot)
        wheels = WheelCommand(command.t, left, right)
        self.recorder.write("command", command.t, command)
        try:
            self.runtime.io_call(self.motors.drive, wheels)
        except MotorLinkLost as exc:
            if self.motor_link_ok:
                log.error("motor link lost: %s", exc)
            self.motor_link_ok = False
            self.stop_motors()
            wheels = WheelCommand(command.t, 0.0, 0.0)
        if not self.motors.link_ok:
            self.motor_link_ok = False
        board.wheels = wheels
        self.recorder.write("wheels", wheels.t, wheels)

    def _emergency_stop(self, now: float, reason: str) -> None:
        command = Command(now, 0.0, 0.0, "safety", reason)
        self.arbiter.decide(now, SafetyVerdict(now, (reason,)))
        self._apply(command)

    def hold(self, reason: str) -> None:
        """Hold the motors at zero from now on (until ``motors_enabled`` is set again)."""
        self.motors_enabled = False
        if self.runtime.started:
            self._apply(Command(self.runtime.now(), 0.0, 0.0, "idle", reason))

    def operator_stop(self, reason: str) -> None:
        """Drop the operator's command and stop now (dead-man release, space bar, lost client)."""
        self.operator = None
        if self.runtime.started and self.board.wheels is not None and not self.board.wheels.is_stop:
            self._apply(Command(self.runtime.now(), 0.0, 0.0, "operator", reason))

    def stop_motors(self) -> None:
        """Command zero on the motors; safe to call at any time, from any exit path."""
        self.runtime.io_call(self.motors.stop)
        now = self.runtime.now() if self.runtime.started else 0.0
        self.board.wheels = WheelCommand(now, 0.0, 0.0)

    # -- running ------------------------------------------------------------------------------
    async def run(self, duration_s: float | None = None) -> str:
        return await self.loop.run(duration_s)
