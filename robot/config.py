"""Configuration: TOML loaded into frozen dataclasses, every key checked.

Unknown keys are errors with a "did you mean" hint; every value is checked against its type
and its allowed range or choices, and the error names the file, the key, the bad value and
what is allowed (after picamera2's configuration checks and pywt's messages). The defaults
below are the configuration; a file only overrides what it names.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robot.errors import ConfigError


def _num(lo: float, hi: float, *, unit: str = "") -> dict[str, Any]:
    return {"bounds": (lo, hi), "unit": unit}


def _choice(*choices: str) -> dict[str, Any]:
    return {"choices": tuple(sorted(choices))}


@dataclass(frozen=True)
class LoopConfig:
    """Task rates (docs/architecture.md) and the compute pool."""

    camera_hz: float = field(default=30.0, metadata=_num(1, 120, unit="Hz"))
    sonar_hz: float = field(default=16.0, metadata=_num(1, 16.67, unit="Hz"))
    path_hz: float = field(default=15.0, metadata=_num(1, 60, unit="Hz"))
    detect_hz: float = field(default=30.0, metadata=_num(1, 120, unit="Hz"))
    control_hz: float = field(default=20.0, metadata=_num(5, 100, unit="Hz"))
    watchdog_hz: float = field(default=2.0, metadata=_num(0.5, 20, unit="Hz"))
    #: the room classifier's rate when ``[models] place = "on"`` (the room changes in seconds)
    place_hz: float = field(default=2.0, metadata=_num(0.1, 30, unit="Hz"))
    #: the detector, classifier and position MLP's rate when ``[models] objects = "on"``
    objects_hz: float = field(default=5.0, metadata=_num(0.1, 30, unit="Hz"))
    #: the localization's rate when ``[localize] enabled`` (each step takes the newest sonar
    #: reading and, with the room classifier on, its newest frame)
    localize_hz: float = field(default=5.0, metadata=_num(0.5, 30, unit="Hz"))
    workers: int = field(default=2, metadata=_num(1, 8))


@dataclass(frozen=True)
class SafetyConfig:
    """The stop rules (docs/safety.md)."""

    #: stop when the range ahead (from the sonar's face) is below this
    stop_distance_m: float = field(default=0.25, metadata=_num(0.05, 2.0, unit="m"))
    #: an obstacle stop clears only above stop distance + this margin
    resume_margin_m: float = field(default=0.05, metadata=_num(0.0, 1.0, unit="m"))
    #: below this range the speed is scaled down towards the stop distance
    slow_distance_m: float = field(default=0.7, metadata=_num(0.1, 4.0, unit="m"))
    #: a range reading older than this many sonar periods is stale
    range_stale_periods: float = field(default=3.0, metadata=_num(1.5, 10))
    #: a frame older than this many camera periods is stale
    frame_stale_periods: float = field(default=3.0, metadata=_num(1.5, 10))
    #: a valid echo vouches for the space ahead for at most this long
    echo_hold_s: float = field(default=1.0, metadata=_num(0.1, 5.0, unit="s"))
    #: a frame whose mean luma is below this is treated as no picture (covered or dead sensor;
    #: video-range YUV puts black at 16, a dim room at 40-60)
    black_frame_luma: float = field(default=24.0, metadata=_num(0, 128))
    #: a stop for an obstacle the camera saw holds this long after it last saw it
    camera_hold_s: float = field(default=1.0, metadata=_num(0.0, 10.0, unit="s"))
    #: the control task stops the robot if a task that feeds it has not finished a step for
    #: this many of its periods
    task_stall_periods: float = field(default=4.0, metadata=_num(1.5, 20))


@dataclass(frozen=True)
class ControlConfig:
    """Speeds and the path-tracking controller (pure pursuit on the ground plane)."""

    cruise_m_s: float = field(default=0.25, metadata=_num(0.02, 1.0, unit="m/s"))
    slow_m_s: float = field(default=0.10, metadata=_num(0.01, 0.5, unit="m/s"))
    max_angular_rad_s: float = field(default=2.5, metadata=_num(0.1, 10.0, unit="rad/s"))
    #: look-ahead distance of the pure-pursuit target on the tape
    lookahead_m: float = field(default=0.35, metadata=_num(0.1, 2.0, unit="m"))
    #: lateral speed reduction: v = cruise / (1 + curvature_slowdown * |curvature|)
    curvature_slowdown: float = field(default=0.25, metadata=_num(0, 10.0, unit="m"))
    #: accelerate no faster than this (stops are immediate)
    max_accel_m_s2: float = field(default=1.0, metadata=_num(0.05, 10.0, unit="m/s^2"))
    #: keep the last path command this long when the tape is lost for a moment
    path_hold_s: float = field(default=0.25, metadata=_num(0.0, 2.0, unit="s"))


@dataclass(frozen=True)
class PathConfig:
    """Baseline tape follower: a colour threshold in the lower image (OpenCV HSV, H in 0..179)."""

    hsv_low: tuple[int, int, int] = field(default=(85, 120, 60), metadata={"item_bounds": (0, 255)})
    hsv_high: tuple[int, int, int] = field(default=(130, 255, 255), metadata={"item_bounds": (0, 255)})
    #: rows above this fraction of the image height are ignored (walls, horizon)
    roi_top: float = field(default=0.2, metadata=_num(0.0, 0.95))
    #: fewer tape pixels than this in the region of interest means "no tape"
    min_pixels: int = field(default=60, metadata=_num(1, 100000))
    #: tape pixels are considered up to this distance ahead on the floor
    max_range_m: float = field(default=1.6, metadata=_num(0.2, 10.0, unit="m"))


@dataclass(frozen=True)
class DetectConfig:
    """Obstacle detection (paper 000, eqs 1-20; docs/detection.md)."""

    #: reading of the paper's formulas: "robust" (units agree) or "literal" (as printed)
    mode: str = field(default="robust", metadata=_choice("robust", "literal"))
    #: N of eq 1: frames averaged into the background model of a robot standing still
    background_frames: int = field(default=30, metadata=_num(2, 1000))
    #: background update rate where nothing changed, and where something did
    alpha: float = field(default=0.02, metadata=_num(0.0, 1.0))
    alpha_masked: float = field(default=0.001, metadata=_num(0.0, 1.0))
    #: a block that differs from the background but stays still this many frames joins it
    #: (a stopped object, or the ghost of one that left); 0 never absorbs
    absorb_frames: int = field(default=30, metadata=_num(0, 100000))
    #: a changed group whose outline is this much weaker now than in the background is the
    #: ghost of something that left, and joins the background at once; 0 turns it off
    ghost_ratio: float = field(default=0.5, metadata=_num(0.0, 1.0))
    #: the ghost test runs on every this many frames of a robot standing still (a ghost stays
    #: put: it joins the background within this many frames)
    ghost_every: int = field(default=4, metadata=_num(1, 100))
    #: "still": the block's mean frame-to-frame difference is below this (grey levels)
    still_threshold: float = field(default=3.0, metadata=_num(0.0, 255.0))
    #: the background's block features are refreshed 1/this of the rows per frame
    refresh_fraction: int = field(default=15, metadata=_num(1, 64))
    #: scale of the noise threshold lambda1
    k_noise: float = field(default=1.0, metadata=_num(0.0, 20.0))
    #: re-estimate the sensor noise every this many frames
    noise_every: int = field(default=8, metadata=_num(1, 1000))
    #: pixel refinement: |frame - reference| above this (grey levels) inside changed blocks
    pixel_threshold: float = field(default=25.0, metadata=_num(1.0, 255.0))
    #: a group of fewer changed blocks is noise, not an obstacle
    min_blocks: int = field(default=2, metadata=_num(1, 1200))
    #: an obstacle's mask spans at least this many rows and holds this many pixels
    min_height_px: int = field(default=8, metadata=_num(1, 480))
    min_pixels: int = field(default=64, metadata=_num(1, 100000))
    #: ... and at least the rows an object this tall standing at its contact point would span
    #: (a dark seam or a shadow on the floor has no height; near the robot a few rows are not one)
    min_height_m: float = field(default=0.03, metadata=_num(0.0, 1.0, unit="m"))
    #: ... and its widest row spans at least this much at its contact distance (a sliver along
    #: the image's edge is no obstacle)
    min_width_m: float = field(default=0.02, metadata=_num(0.0, 1.0, unit="m"))
    #: obstacles farther than this (from the sonar's face) are not reported ahead
    max_range_m: float = field(default=3.0, metadata=_num(0.2, 20.0, unit="m"))
    #: margin added to the robot's half width for the corridor it sweeps
    corridor_margin_m: float = field(default=0.05, metadata=_num(0.0, 1.0, unit="m"))
    #: an obstacle ahead counts for safety once seen in this many consecutive frames
    confirm_frames: int = field(default=3, metadata=_num(1, 30))
    #: while a new reference warms up, the last obstacle ahead is held this long
    hold_s: float = field(default=1.5, metadata=_num(0.0, 10.0, unit="s"))
    #: below this commanded speed (and turn rate x wheel base) the robot counts as still
    still_speed_m_s: float = field(default=0.005, metadata=_num(0.0, 0.5, unit="m/s"))
    #: appearance cue fused with the change detection: "segment" (the U-Net's obstacle class,
    #: `[models] dir`/segment.onnx, which needs an "obstacle" class) or "off" (change only)
    appearance: str = field(default="segment", metadata=_choice("segment", "off"))
    #: a block joins the changed blocks when this share of its pixels is of the obstacle class
    appearance_fraction: float = field(default=0.5, metadata=_num(0.05, 1.0))
    #: on a moving robot, an obstacle only the appearance cue found counts as ahead (for safety)
    #: only if change detection found part of it in this frame or the one before: a mark on the
    #: floor aligns, what stands up shows parallax near the robot (a robot standing still trusts
    #: the cue alone)
    corroborate_moving: bool = True


@dataclass(frozen=True)
class RobotConfig:
    """Geometry and motor calibration of the robot (``robot calibrate`` writes these)."""

    wheel_base_m: float = field(default=0.15, metadata=_num(0.05, 1.0, unit="m"))
    max_wheel_speed_m_s: float = field(default=0.6, metadata=_num(0.05, 5.0, unit="m/s"))
    camera_height_m: float = field(default=0.12, metadata=_num(0.02, 2.0, unit="m"))
    camera_pitch_deg: float = field(default=20.0, metadata=_num(-10, 80, unit="deg"))
    camera_x_m: float = field(default=0.07, metadata=_num(-0.5, 0.5, unit="m"))
    camera_hfov_deg: float = field(default=62.2, metadata=_num(20, 170, unit="deg"))
    camera_vfov_deg: float = field(default=48.8, metadata=_num(15, 140, unit="deg"))
    camera_width_px: int = field(default=320, metadata=_num(64, 4096))
    camera_height_px: int = field(default=240, metadata=_num(48, 4096))
    sonar_x_m: float = field(default=0.09, metadata=_num(-0.5, 0.5, unit="m"))
    #: half the width of the robot (its widest part), for the corridor it sweeps
    half_width_m: float = field(default=0.09, metadata=_num(0.02, 1.0, unit="m"))
    #: duty below which the wheels do not turn (compensated by the wheel mapping)
    motor_dead_band: float = field(default=0.10, metadata=_num(0.0, 0.5))
    #: time constant of the wheels' response to a new command (for dead reckoning)
    motor_lag_s: float = field(default=0.08, metadata=_num(0.0, 1.0, unit="s"))
    #: per-side gain trims (1 = no trim)
    trim_left: float = field(default=1.0, metadata=_num(0.5, 1.5))
    trim_right: float = field(default=1.0, metadata=_num(0.5, 1.5))
    #: camera intrinsics JSON written by ``robot calibrate camera`` (empty: ideal camera from
    #: the fields of view); scaled to ``camera_width_px`` x ``camera_height_px`` when it was
    #: calibrated at another resolution
    intrinsics_file: str = ""
    #: sonar calibration (``robot calibrate sonar``): distance = scale * raw + offset
    sonar_scale: float = field(default=1.0, metadata=_num(0.5, 1.5))
    sonar_offset_m: float = field(default=0.0, metadata=_num(-0.5, 0.5, unit="m"))


@dataclass(frozen=True)
class DriversConfig:
    """Which backend each device uses, and its pins or port."""

    camera: str = field(default="picamera2", metadata=_choice("picamera2", "sim", "video"))
    sonar: str = field(default="hcsr04", metadata=_choice("hcsr04", "sim"))
    motors: str = field(default="gpio", metadata=_choice("gpio", "serial", "sim"))
    video_path: str = ""
    sonar_trigger_pin: int = field(default=23, metadata=_num(0, 27))
    sonar_echo_pin: int = field(default=24, metadata=_num(0, 27))
    gpio_motor_kind: str = field(default="robot", metadata=_choice("robot", "phase_enable"))
    left_motor_pins: tuple[int, int] = field(default=(17, 18), metadata={"item_bounds": (0, 27)})
    right_motor_pins: tuple[int, int] = field(default=(22, 27), metadata={"item_bounds": (0, 27)})
    serial_url: str = "/dev/serial0"
    serial_baudrate: int = field(default=115200, metadata=_num(1200, 4_000_000))


@dataclass(frozen=True)
class ServiceConfig:
    """The service on the robot (``robot run``), its socket, its run folders and recordings."""

    #: the control socket ``robot drive`` talks to (mode 0660, group ``socket_group``)
    socket_path: str = "/run/robot/robot.sock"
    socket_group: str = "robot"
    #: held (flock) by whichever process owns the hardware
    lock_path: str = "/run/robot/hardware.lock"
    #: run folders go here, one per drive
    runs_dir: str = "/var/lib/robot/runs"
    #: keep at most this many run folders and this many megabytes of them (oldest go first)
    keep_runs: int = field(default=50, metadata=_num(1, 100000))
    keep_mb: float = field(default=2000.0, metadata=_num(10.0, 1e7, unit="MB"))
    #: stop recording (never driving) when the disk has less than this free
    min_free_mb: float = field(default=200.0, metadata=_num(0.0, 1e6, unit="MB"))
    #: MCAP: close a chunk at least this often, start a new file beyond this size
    flush_s: float = field(default=1.0, metadata=_num(0.1, 60.0, unit="s"))
    max_file_mb: float = field(default=64.0, metadata=_num(1.0, 100000.0, unit="MB"))
    #: record every n-th camera frame (JPEG)
    frame_every: int = field(default=3, metadata=_num(1, 1000))
    jpeg_quality: int = field(default=80, metadata=_num(10, 100))
    #: bounds of a drive request
    max_drive_s: float = field(default=600.0, metadata=_num(1.0, 86400.0, unit="s"))
    #: the operator's dead-man: no key for this long stops tele-operation
    deadman_s: float = field(default=0.3, metadata=_num(0.05, 2.0, unit="s"))
    #: start a drive of this many seconds on boot (0: hold until one is requested)
    mission_s: float = field(default=0.0, metadata=_num(0.0, 86400.0, unit="s"))
    #: with [drivers] = "sim": the world the simulated twins share
    sim_world: str = "office"


@dataclass(frozen=True)
class ModelsConfig:
    """The ONNX models (docs/models.md): where they are, and onnxruntime's threads."""

    #: folder holding NAME.onnx and NAME.json (empty: the models/ folder shipped with the firmware)
    dir: str = ""
    #: intra-op threads of each onnxruntime session (the compute pool runs sessions side by side)
    threads: int = field(default=1, metadata=_num(1, 4))
    #: which follower finds the path: the U-Net (`segment`) or the colour threshold (`colour`)
    path_follower: str = field(default="segment", metadata=_choice("segment", "colour"))
    #: run the room classifier (`place`) on the newest frame at `[loop] place_hz`; the status's `room`
    place: str = field(default="off", metadata=_choice("on", "off"))
    #: the room estimate's filter: the mean time the robot stays in one room (0: each frame alone)
    place_dwell_s: float = field(default=10.0, metadata=_num(0.0, 3600.0, unit="s"))
    #: run the detector, the classifier on its boxes and the position MLP on the newest frame at
    #: `[loop] objects_hz`: the `/objects` topic and the status's `objects`
    objects: str = field(default="off", metadata=_choice("on", "off"))


@dataclass(frozen=True)
class TrackConfig:
    """The objects task's global-nearest-neighbour tracker (paper 001; docs/models.md)."""

    #: squared Mahalanobis distance a box may lie from a track (chi-square, 2 dof: 9.21 is 99 %)
    gate: float = field(default=9.21, metadata=_num(1.0, 100.0))
    #: a box with this share of its area inside a larger box at the same floor point is a part
    #: of that one's obstacle (the detector may box a chair whole and one side apart)
    part_of: float = field(default=0.7, metadata=_num(0.0, 1.0))
    #: measurements that confirm a track
    confirm_hits: int = field(default=3, metadata=_num(1, 100))
    #: updates in a row a track may be missed while in view before it is dropped
    max_missed: int = field(default=3, metadata=_num(1, 100))
    #: a box this near the image's sides or bottom is taken for cut by the border and not
    #: measured, and a track whose floor point is this near them counts no miss
    view_margin_px: int = field(default=8, metadata=_num(0, 1000, unit="px"))
    #: a track not measured for this long is dropped (in view or not)
    max_coast_s: float = field(default=2.0, metadata=_num(0.1, 60.0, unit="s"))
    #: a track whose position is no better known than this is dropped
    max_sigma_m: float = field(default=1.0, metadata=_num(0.05, 10.0, unit="m"))
    #: the constant-velocity model's white-noise acceleration (a walker speeding up, turning)
    accel_m_s2: float = field(default=0.3, metadata=_num(0.01, 20.0, unit="m/s^2"))
    #: a new track's speed uncertainty
    initial_speed_sigma_m_s: float = field(default=1.0, metadata=_num(0.01, 10.0, unit="m/s"))
    #: a floor point's error along the line of sight: this plus `range_sigma_frac` of its distance
    range_sigma_m: float = field(default=0.02, metadata=_num(0.0, 1.0, unit="m"))
    range_sigma_frac: float = field(default=0.11, metadata=_num(0.0, 1.0))
    #: a floor point's error across the line of sight, as an angle
    bearing_sigma_rad: float = field(default=0.03, metadata=_num(0.0, 0.5, unit="rad"))
    #: nearer than this the track takes the mathematical solution's floor point, beyond it the MLP's
    geometry_below_m: float = field(default=1.0, metadata=_num(0.0, 10.0, unit="m"))
    #: the optical flow's error on an object's speed across the line of sight (0: flow not used)
    flow_sigma_m_s: float = field(default=0.15, metadata=_num(0.0, 5.0, unit="m/s"))
    #: a flow speed whose squared distance from the track's (chi-square, 1 dof) is over this is
    #: not taken (6.63 is 99 %)
    flow_gate: float = field(default=6.63, metadata=_num(0.1, 100.0))
    #: a confirmed track is `moving` when its velocity across the line of sight is over
    #: `moving_speed_m_s`, or along it over `moving_along_m_s` (along it the floor points'
    #: drift as the range closes reads as up to 1 m/s), each with its squared distance from 0
    #: over `moving_gate` (chi-square, 1 dof: 3.84 is 95 %)
    moving_speed_m_s: float = field(default=0.15, metadata=_num(0.0, 5.0, unit="m/s"))
    moving_along_m_s: float = field(default=1.5, metadata=_num(0.0, 10.0, unit="m/s"))
    moving_gate: float = field(default=3.84, metadata=_num(0.0, 100.0))


@dataclass(frozen=True)
class LocalizeConfig:
    """The Monte Carlo localization on the map (docs/localization.md)."""

    #: run it at `[loop] localize_hz`: the status's `pose` and the `/localize` topic
    enabled: bool = False
    #: the map: a world name or a world TOML file (empty: `robot sim` takes the simulated world)
    map: str = ""
    #: the map holds the standing obstacles of the world file as well as its walls
    static_obstacles: bool = True
    particles: int = field(default=250, metadata=_num(20, 20000))
    #: where the particles start: about the map's `[start]` pose, or over every room's floor
    start: str = field(default="map", metadata=_choice("map", "global"))
    start_sigma_m: float = field(default=0.05, metadata=_num(0.0, 10.0, unit="m"))
    start_sigma_rad: float = field(default=0.05, metadata=_num(0.0, 3.2, unit="rad"))
    #: the odometry motion model's noise: of the distance, of the turn, and a turn per metre
    distance_noise: float = field(default=0.15, metadata=_num(0.0, 1.0))
    turn_noise: float = field(default=0.2, metadata=_num(0.0, 1.0))
    turn_per_m_sigma_rad: float = field(default=0.2, metadata=_num(0.0, 1.0, unit="rad/m"))
    #: the spread of the particles' own dead-reckoning drift at the start, and its random walk
    drift_sigma_rad_m: float = field(default=0.2, metadata=_num(0.0, 2.0, unit="rad/m"))
    drift_walk_rad_m: float = field(default=0.01, metadata=_num(0.0, 1.0, unit="rad/m"))
    #: the spread added when the motion since the last step is not known
    lost_sigma_m: float = field(default=0.1, metadata=_num(0.0, 5.0, unit="m"))
    lost_sigma_rad: float = field(default=0.1, metadata=_num(0.0, 3.2, unit="rad"))
    #: a particle this near a wall or outside every room has its weight multiplied by `blocked_weight`
    wall_margin_m: float = field(default=0.05, metadata=_num(0.0, 1.0, unit="m"))
    blocked_weight: float = field(default=0.01, metadata=_num(0.0, 1.0))
    #: the sonar's beam model: the expected range's error, and the weights of a hit, of
    #: something nearer than the map holds (an exponential of this rate) and of a random echo
    range_sigma_m: float = field(default=0.1, metadata=_num(0.001, 1.0, unit="m"))
    range_hit: float = field(default=0.7, metadata=_num(0.0, 1.0))
    range_short: float = field(default=0.2, metadata=_num(0.0, 1.0))
    range_short_rate_1_m: float = field(default=1.0, metadata=_num(0.01, 100.0, unit="1/m"))
    range_random: float = field(default=0.1, metadata=_num(0.0, 1.0))
    #: a surface met further than this from its normal gives no echo
    max_incidence_deg: float = field(default=50.0, metadata=_num(0.0, 90.0, unit="deg"))
    #: leave out a sonar reading that the camera's confirmed obstacle ahead explains (within 3
    #: sigma of each other and `camera_gate_m`): a person standing, a chair moved, not the map
    skip_camera_obstacles: bool = True
    camera_gate_m: float = field(default=0.15, metadata=_num(0.0, 5.0, unit="m"))
    #: the likelihood of a NO_ECHO where the map has a surface within range
    no_echo_miss: float = field(default=0.2, metadata=_num(0.001, 1.0))
    #: the room CNN's probabilities are raised to this power (0: not used) and floored
    place_weight: float = field(default=0.5, metadata=_num(0.0, 1.0))
    place_floor: float = field(default=0.02, metadata=_num(0.0, 1.0))
    #: the path follower's look-ahead point is this far from the map's tape (0: not used), over
    #: a floor of `path_outlier`
    path_sigma_m: float = field(default=0.03, metadata=_num(0.0, 1.0, unit="m"))
    path_outlier: float = field(default=0.1, metadata=_num(0.0, 1.0))
    #: a step takes its measurements only once the robot has moved or turned this much since
    #: the last that did (standing still, the same readings would shrink the cloud to a point)
    update_min_m: float = field(default=0.02, metadata=_num(0.0, 5.0, unit="m"))
    update_min_rad: float = field(default=0.05, metadata=_num(0.0, 3.2, unit="rad"))
    #: resample when the effective sample size falls under this share of the particles
    resample_ess: float = field(default=0.5, metadata=_num(0.0, 1.0))
    #: recovery: the fast and slow averages of each sensor's likelihood; when the fast one falls
    #: under `recover_ratio` of the slow one, up to `recover_max` of the particles (0: never)
    #: are drawn afresh about the belief with this spread
    recover_alpha_fast: float = field(default=0.3, metadata=_num(0.0, 1.0))
    recover_alpha_slow: float = field(default=0.02, metadata=_num(0.0, 1.0))
    recover_ratio: float = field(default=0.5, metadata=_num(0.01, 1.0))
    #: off by default: a person standing where the map has none reads short, and the particles
    #: drawn afresh then fit the map's wall behind (docs/localization.md)
    recover_max: float = field(default=0.0, metadata=_num(0.0, 1.0))
    recover_sigma_m: float = field(default=0.3, metadata=_num(0.0, 10.0, unit="m"))
    recover_sigma_rad: float = field(default=0.3, metadata=_num(0.0, 3.2, unit="rad"))


@dataclass(frozen=True)
class Config:
    loop: LoopConfig = field(default_factory=LoopConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    path: PathConfig = field(default_factory=PathConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    drivers: DriversConfig = field(default_factory=DriversConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)

    def replace(self, section: str, **changes: Any) -> Config:
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **changes)})


# -- loading ----------------------------------------------------------------------------------


def load_config(
    path: str | Path | Sequence[str | Path] | None = None, *, overrides: dict[str, Any] | None = None
) -> Config:
    """Load ``path`` (TOML) over the defaults; ``None`` gives the defaults.

    A list of paths is layered in order: a later file overrides the keys it names (the robot's
    config, then the calibration file ``robot calibrate`` writes). Every file is checked on its
    own, so an error names the file that holds the bad key."""
    paths: list[str | Path] = [] if path is None else [path] if isinstance(path, str | Path) else list(path)
    data: dict[str, Any] = {}
    source = "<defaults>"
    for one in paths:
        source = str(one)
        try:
            layer = tomllib.loads(Path(one).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{source}: config file not found") from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{source}: cannot read config: {exc}") from None
        _build(Config, layer, source, "")  # names the file holding a bad key
        for section, table in layer.items():
            data.setdefault(section, {}).update(table)
    if overrides:
        for dotted, value in overrides.items():
            section, _, key = dotted.partition(".")
            data.setdefault(section, {})[key] = value
    return _build(Config, data, source if len(paths) <= 1 else ", ".join(map(str, paths)), "")


def _did_you_mean(name: str, allowed: list[str]) -> str:
    close = difflib.get_close_matches(name, allowed, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _build(cls: type, data: Any, source: str, prefix: str) -> Any:
    where = prefix.rstrip(".") or "top level"
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {where} must be a table; got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for key in data:
        if key not in fields:
            allowed = sorted(fields)
            raise ConfigError(
                f"{source}: unknown key '{prefix}{key}'{_did_you_mean(key, allowed)}; "
                f"allowed in {where}: {', '.join(allowed)}"
            )
    values = {}
    for name, f in fields.items():
        if name not in data:
            continue
        hint = hints[name]
        key = f"{prefix}{name}"
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, data[name], source, f"{key}.")
        else:
            values[name] = _check_value(hint, f.metadata, data[name], source, key)
    return cls(**values)


def _check_value(hint: Any, meta: Any, value: Any, source: str, key: str) -> Any:
    origin = typing.get_origin(hint)
    if origin is tuple:
        item_types = typing.get_args(hint)
        if not isinstance(value, list | tuple) or len(value) != len(item_types):
            raise ConfigError(f"{source}: `{key}` must be a list of {len(item_types)} numbers; got {value!r}")
        lo, hi = meta.get("item_bounds", (-math.inf, math.inf))
        out = []
        for i, (item, item_type) in enumerate(zip(value, item_types, strict=True)):
            out.append(_check_scalar(item_type, {"bounds": (lo, hi)}, item, source, f"{key}[{i}]"))
        return tuple(out)
    if isinstance(hint, types.UnionType):
        raise ConfigError(f"{source}: `{key}` has an unsupported type")  # not used by Config
    return _check_scalar(hint, meta, value, source, key)


def _check_scalar(hint: Any, meta: Any, value: Any, source: str, key: str) -> Any:
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: `{key}` must be true or false; got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: `{key}` must be a string; got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(
                f"{source}: `{key}` must be one of {', '.join(repr(c) for c in choices)}; "
                f"got {value!r}{_did_you_mean(value, list(choices))}"
            )
        return value
    if hint in (int, float):
        ok_type = isinstance(value, int) if hint is int else isinstance(value, int | float)
        lo, hi = meta.get("bounds", (-math.inf, math.inf))
        unit = f" {meta['unit']}" if meta.get("unit") else ""
        kind = "an integer" if hint is int else "a number"
        if isinstance(value, bool) or not ok_type or not math.isfinite(value) or not (lo <= value <= hi):
            raise ConfigError(f"{source}: `{key}` must be {kind} in [{lo:g}, {hi:g}]{unit}; got {value!r}")
        return hint(value)
    raise ConfigError(f"{source}: `{key}` has an unsupported type {hint!r}")


def sim_config(base: Config | None = None) -> Config:
    """``base`` with every driver switched to its simulated twin."""
    base = base or Config()
    return base.replace("drivers", camera="sim", sonar="sim", motors="sim")


def describe_markdown() -> str:
    """Every key with its default and allowed values, as the Markdown of ``docs/config.md``."""
    lines = [
        "# Configuration",
        "",
        "The firmware reads TOML files (`--config FILE`, repeatable: later files override earlier",
        "ones, e.g. the robot's config then the calibration `robot calibrate` writes); every key is",
        "optional and overrides the default below. Unknown keys and bad values are errors that name the file,",
        "the key, the value and what is allowed. This page is generated from `robot/config.py`",
        "(`python -c 'import robot.config as c; print(c.describe_markdown())'`); a test keeps it",
        "in step.",
        "",
    ]
    hints = typing.get_type_hints(Config)
    for section in dataclasses.fields(Config):
        cls = hints[section.name]
        lines += [f"## `[{section.name}]`", "", (cls.__doc__ or "").strip().splitlines()[0], ""]
        lines += ["| key | default | allowed |", "| --- | --- | --- |"]
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            meta = f.metadata
            if "choices" in meta:
                allowed = ", ".join(f"`{c}`" for c in meta["choices"])
            elif "bounds" in meta:
                lo, hi = meta["bounds"]
                allowed = f"[{lo:g}, {hi:g}]" + (f" {meta['unit']}" if meta.get("unit") else "")
            elif "item_bounds" in meta:
                lo, hi = meta["item_bounds"]
                allowed = f"each in [{lo:g}, {hi:g}]"
            else:
                allowed = "any string"
            shown = list(default) if isinstance(default, tuple) else default
            text = f'"{shown}"' if isinstance(shown, str) else str(shown).lower() if isinstance(shown, bool) else str(shown)
            lines.append(f"| `{f.name}` | `{text}` | {allowed} |")
        lines.append("")
    return "\n".join(lines)
