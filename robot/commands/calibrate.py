"""``robot calibrate camera|sonar|motors``: measure, then write the ``[robot]`` keys found to
the calibration TOML (``--out``) that the firmware loads after its config (docs/calibration.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from robot.errors import UsageError

#: the calibration file on the robot (the service loads it after /etc/robot/robot.toml)
ROBOT_CALIBRATION = "/var/lib/robot/calibration.toml"
#: the HC-SR04's range (``drivers.types.SONAR_MIN_RANGE_M`` / ``SONAR_MAX_RANGE_M``, which a
#: test keeps in step; not imported here so that building the parser stays light)
SONAR_MIN_RANGE_M = 0.02
SONAR_MAX_RANGE_M = 4.0


def _number(name: str, lo: float, hi: float, kind: type = float):  # type: ignore[no-untyped-def]
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"`{name}` must be {'an integer' if kind is int else 'a number'}; got {text!r}") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"`{name}` must be in [{lo:g}, {hi:g}]; got {text!r}")
        return value

    return parse


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", type=Path, action="append", default=[], metavar="FILE",
        help="the robot's config TOML (repeatable, later files override); the --out file is layered on top",
    )
    p.add_argument(
        "--out", type=Path, default=Path("calibration.toml"),
        help=f"calibration TOML to update (default ./calibration.toml; on the robot {ROBOT_CALIBRATION})",
    )
    p.add_argument("--dry-run", action="store_true", help="measure and print, write nothing")
    p.add_argument("--json", action="store_true", help="print one JSON object")


#: the guided drive's options: flag -> (robot.calibrate.MotorDrive field, default, help); the
#: bounds are checked by MotorDrive, and a test keeps these defaults equal to its own
DRIVE_OPTIONS = {
    "--pulse-s": ("pulse_s", 0.6, "dead-band pulse, s"),
    "--start": ("start", 0.02, "first dead-band duty"),
    "--step": ("step", 0.02, "dead-band duty step"),
    "--max-duty": ("max_duty", 0.5, "highest dead-band duty"),
    "--speed": ("speed_m_s", 0.2, "straight-drive speed, m/s"),
    "--drive-s": ("drive_s", 4.0, "straight-drive time, s"),
}


def register(sub: argparse._SubParsersAction) -> None:
    # nothing from robot.calibrate here: every ``robot`` command builds this parser
    cal = sub.add_parser("calibrate", help="calibrate the camera, the sonar or the motors")
    kinds = cal.add_subparsers(dest="calibrate_command", required=True, parser_class=type(cal))

    cam = kinds.add_parser("camera", help="camera intrinsics from chessboard images (OpenCV)")
    cam.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder of chessboard images")
    cam.add_argument("--glob", default=None, metavar="PATTERN", help="only these files of DIR, e.g. 'left*.jpg' (default: every image)")
    cam.add_argument("--board", default="9x6", help="inner corners per row x per column (default 9x6)")
    cam.add_argument("--square-mm", type=_number("--square-mm", 0.01, 1000.0), default=25.0, help="side of one square, mm (default 25)")
    cam.add_argument(
        "--subpix-half", type=_number("--subpix-half", 1, 50, int), default=None, metavar="PX",
        help="cornerSubPix half window (default: 0.4 of the corner spacing, at most 11)",
    )
    cam.add_argument(
        "--intrinsics", type=Path, default=None, metavar="FILE",
        help="intrinsics JSON to write (default camera_intrinsics.json beside --out)",
    )
    _common(cam)

    sonar = kinds.add_parser("sonar", help="sonar scale and offset from readings at known distances")
    where = sonar.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--at", type=_number("--at", SONAR_MIN_RANGE_M, SONAR_MAX_RANGE_M), action="append", metavar="M",
        help="a target distance from the sensor's face, m (repeatable; guided, on the robot)",
    )
    where.add_argument("--readings", type=Path, metavar="CSV", help="true_m,raw_m rows instead of the sensor")
    sonar.add_argument("--samples", type=_number("--samples", 1, 100, int), default=9, help="pings per distance, median kept (default 9)")
    sonar.add_argument("--save-readings", type=Path, default=None, metavar="CSV", help="also write the readings as CSV")
    _common(sonar)

    motors = kinds.add_parser("motors", help="motor dead band and trims from a short guided drive")
    motors.add_argument("--readings", type=Path, metavar="TOML", help="dead-band steps and/or a straight drive instead of driving")
    motors.add_argument("--only", choices=("dead-band", "trim"), default=None, help="calibrate only this (guided)")
    for flag, (field, default, text) in DRIVE_OPTIONS.items():
        motors.add_argument(
            flag, dest=field, type=_number(flag, -math.inf, math.inf), default=default, help=f"{text} (default {default:g})"
        )
    motors.add_argument("--save-readings", type=Path, default=None, metavar="TOML", help="also write the readings as TOML")
    _common(motors)
    cal.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.calibrate_command == "camera":
        return _camera(args)
    if args.calibrate_command == "sonar":
        return _sonar(args)
    return _motors(args)


def _load(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from robot.config import load_config

    layers = [*args.config]
    if args.out.exists():
        layers.append(args.out)
    return load_config(layers or None)


def _write(args: argparse.Namespace, keys: dict[str, Any]) -> str | None:
    from robot.calibrate import update_calibration_file

    if args.dry_run:
        return None
    return str(update_calibration_file(args.out, keys))


def _emit(args: argparse.Namespace, result: dict[str, Any], lines: list[str]) -> None:
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("\n".join(lines))


# -- camera -----------------------------------------------------------------------------------


def _camera(args: argparse.Namespace) -> int:
    from robot.calibrate import calibrate_camera, parse_board, write_json_atomic
    from robot.geometry import PinholeCamera

    board = parse_board(args.board)
    cfg = _load(args)
    cal = calibrate_camera(args.images, pattern=args.glob, board=board, square_mm=args.square_mm, half_window=args.subpix_half)
    r = cfg.robot
    data = cal.to_json()
    data["subpix_half"] = args.subpix_half if args.subpix_half is not None else "auto"
    intrinsics = (args.intrinsics or args.out.parent / "camera_intrinsics.json").absolute()
    result: dict[str, Any] = dict(data)
    try:
        stream = PinholeCamera.from_opencv(
            cal.image_size, cal.fx, cal.fy, cal.cx, cal.cy, cal.dist,
            width_px=r.camera_width_px, height_px=r.camera_height_px, source=f"`--images` {args.images}",
        )
    except UsageError:
        if not args.dry_run:
            raise
        stream = None
    if stream is not None:
        # at the configured stream size, in OpenCV's convention like the rest
        result["at_stream"] = {
            "size": [stream.width_px, stream.height_px],
            "fx": stream.fx, "fy": stream.fy, "cx": stream.cx - 0.5, "cy": stream.cy - 0.5,
        }
    written = None
    if not args.dry_run:
        write_json_atomic(intrinsics, data)
        written = _write(args, {"intrinsics_file": str(intrinsics)})
        result["intrinsics_file"] = str(intrinsics)
    result["calibration_file"] = written
    w, h = cal.image_size
    lines = [
        f"camera: {cal.views_used} views of the {board[0]}x{board[1]} board at {w}x{h}, RMS reprojection error {cal.rms:.3f} px",
        f"  fx {cal.fx:.2f}  fy {cal.fy:.2f}  cx {cal.cx:.2f}  cy {cal.cy:.2f}  (+- {cal.sigma['fx']:.2f} {cal.sigma['fy']:.2f} "
        f"{cal.sigma['cx']:.2f} {cal.sigma['cy']:.2f}, OpenCV convention)",
        "  dist " + " ".join(f"{k:.4f}" for k in cal.dist),
    ]
    if stream is not None:
        a = result["at_stream"]
        lines.append(f"  at {stream.width_px}x{stream.height_px}: fx {a['fx']:.2f}  fy {a['fy']:.2f}  cx {a['cx']:.2f}  cy {a['cy']:.2f}")
    lines.append("  used: " + ", ".join(f"{v.file} ({v.rms_px:.2f} px)" for v in cal.views if v.used))
    for v in cal.rejected:
        lines.append(f"  rejected: {v.file}: {v.reason}")
    if written:
        lines.append(f"intrinsics written to {intrinsics}; `[robot] intrinsics_file` set in {written}")
    _emit(args, result, lines)
    return 0


# -- sonar ------------------------------------------------------------------------------------


def _sonar(args: argparse.Namespace) -> int:
    import asyncio

    from robot.calibrate import (
        ConsoleOperator,
        fit_sonar,
        guided_sonar_readings,
        read_sonar_readings,
        write_sonar_readings,
    )

    cfg = _load(args)
    if args.readings is not None:
        points = read_sonar_readings(args.readings)
        source = f"`--readings` {args.readings}"
    else:
        if len({round(d, 3) for d in args.at}) < 2:
            raise UsageError(f"`--at` needs 2 or more distinct distances for a fit; got {', '.join(f'{d:g}' for d in args.at)}")
        if cfg.drivers.sonar != "hcsr04":
            raise UsageError(
                f"`[drivers] sonar = {cfg.drivers.sonar!r}`: the guided calibration reads the HC-SR04 "
                "(sonar = \"hcsr04\"); use `--readings FILE` otherwise"
            )
        from drivers.sonar import HCSR04
        from robot.hardware import hardware_lock

        with hardware_lock(cfg.service.lock_path, purpose="calibrate sonar"):
            # raw ranges: no calibration applied while calibrating
            sensor = HCSR04(cfg.drivers.sonar_trigger_pin, cfg.drivers.sonar_echo_pin)
            try:
                with asyncio.Runner() as runner:
                    points = guided_sonar_readings(sensor, args.at, args.samples, ConsoleOperator(), runner)
            finally:
                sensor.close()
        source = "the guided readings"
    if args.save_readings is not None:
        write_sonar_readings(args.save_readings, points)
    fit = fit_sonar(points, source=source)
    written = _write(args, {"sonar_scale": round(fit.scale, 5), "sonar_offset_m": round(fit.offset_m, 5)})
    result = fit.to_json() | {"calibration_file": written}
    lines = [f"sonar: distance = {fit.scale:.4f} * raw + {fit.offset_m:+.4f} m over {len(fit.points)} readings, "
             f"residual RMS {fit.rms_m * 1000:.1f} mm"]
    lines += [f"  true {t:.3f} m  raw {raw:.4f} m  residual {res * 1000:+.1f} mm"
              for (t, raw), res in zip(fit.points, fit.residuals_m, strict=True)]
    if written:
        lines.append(f"`[robot] sonar_scale`, `sonar_offset_m` set in {written}")
    _emit(args, result, lines)
    return 0


# -- motors -----------------------------------------------------------------------------------


@contextlib.contextmanager
def _hangup_and_term_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP (an ssh session dropped) end a drive like Ctrl-C, through every
    ``finally`` that stops the motors, instead of killing the process with the wheels on."""

    def interrupt(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def open_motors(cfg: Any) -> Any:
    """The motor driver ``[drivers] motors`` names (not the simulated twin: a guided
    calibration drives real wheels)."""
    d = cfg.drivers
    if d.motors == "gpio":
        from drivers.gpio_motors import GpioMotors

        return GpioMotors(d.left_motor_pins, d.right_motor_pins, kind=d.gpio_motor_kind)
    if d.motors == "serial":
        from drivers.serial_motors import SerialMotors

        return SerialMotors(d.serial_url, baudrate=d.serial_baudrate)
    raise UsageError(
        f"`[drivers] motors = {d.motors!r}`: the guided calibration drives the real motors (\"gpio\" or "
        "\"serial\"); use `--readings FILE` otherwise"
    )


def _motors(args: argparse.Namespace) -> int:
    import asyncio

    from robot.calibrate import (
        ConsoleOperator,
        MotorDrive,
        guided_motor_calibration,
        motor_calibration,
        read_motor_readings,
    )

    cfg = _load(args)
    r = cfg.robot
    if args.readings is not None:
        if args.only is not None:
            raise UsageError("`--only` selects what the guided drive measures; with `--readings` the file decides")
        readings = read_motor_readings(args.readings, trim_left=r.trim_left, trim_right=r.trim_right)
        cal = motor_calibration(readings, r.wheel_base_m, source=f"`--readings` {args.readings}")
    else:
        values = {field: getattr(args, field) for field, _, _ in DRIVE_OPTIONS.values()}
        values["speed_m_s"] = min(values["speed_m_s"], r.max_wheel_speed_m_s)
        drive = MotorDrive(**values)
        from robot.hardware import hardware_lock

        with hardware_lock(cfg.service.lock_path, purpose="calibrate motors"), _hangup_and_term_interrupt():
            motors = open_motors(cfg)
            try:
                with asyncio.Runner() as runner:
                    if hasattr(motors, "attach"):
                        runner.run(_attach(motors))
                    cal = guided_motor_calibration(
                        motors, runner, ConsoleOperator(), r, drive,
                        dead_band=args.only != "trim", trim=args.only != "dead-band",
                    )
            finally:
                try:
                    motors.stop()
                finally:
                    motors.close()
    if args.save_readings is not None:
        args.save_readings.write_text(cal.readings.to_toml())
    keys = cal.robot_keys()
    written = _write(args, keys)
    result = cal.to_json() | {"calibration_file": written}
    lines = ["motors:"]
    if cal.dead_band is not None:
        lines.append(f"  dead band: left {cal.dead_band.left:.3f}, right {cal.dead_band.right:.3f} -> motor_dead_band {cal.dead_band.dead_band:.3f}")
    if cal.trims is not None:
        lines.append(f"  right/left speed {cal.ratio:.4f} -> trim_left {cal.trims[0]:.4f}, trim_right {cal.trims[1]:.4f}")
    if written:
        lines.append(f"`[robot] {'`, `'.join(keys)}` set in {written}")
    _emit(args, result, lines)
    return 0


async def _attach(motors: Any) -> None:
    motors.attach()
