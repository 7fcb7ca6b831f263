"""``robot motors-off``: stop the motors from outside the firmware, whatever state it left them in.

The systemd unit runs it as ``ExecStopPost=``, after every stop of the service: a clean
stop, a crash, a watchdog kill or a failed preflight. It reads the ``[drivers]`` section of
the same config files as ``robot run`` and

- ``motors = "gpio"``: opens every motor pin (``left_motor_pins``, ``right_motor_pins``) as
  a gpiozero ``DigitalOutputDevice`` starting low, reads each back, holds them low for
  ``--hold`` seconds and releases them (gpiozero's lgpio pins then turn into inputs; see
  ``docs/wiring.md`` for the pull-downs that keep the bridge off from there);
- ``motors = "serial"``: opens the port and sends the protocol's stop frame (``S``), then
  waits for the controller's acknowledgement that both wheels are at zero;
- ``motors = "sim"``: nothing to stop.

A process that died holding the pins has released them (the kernel frees a dead process's
GPIO lines), so they can be claimed again here. Exit status 0 once the motors are known
stopped; otherwise 1 and one line naming the pins or the port and what went wrong. A bad
config is a usage error (status 2).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from robot.errors import UsageError

#: the longest --hold and --timeout accepted, s (the unit's stop timeout is 10 s)
MAX_WAIT_S = 5.0


def _seconds(flag: str, *, zero_ok: bool) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or not (0.0 <= value if zero_ok else 0.0 < value) or value > MAX_WAIT_S:
            bounds = f"{'[' if zero_ok else '('}0, {MAX_WAIT_S:g}]"
            raise argparse.ArgumentTypeError(f"`{flag}` must be a number of seconds in {bounds}; got {text!r}")
        return value

    return parse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "motors-off",
        help="stop the motors: motor pins low, or the stop frame to a serial controller (the unit's ExecStopPost)",
        description=(
            "Stop the motors from outside the firmware, as the [drivers] section of the config says: "
            "drive every motor pin low (gpio), send the stop frame and wait for its acknowledgement "
            "(serial), or nothing (sim). Exit 0 once the motors are stopped, 1 with one line otherwise."
        ),
    )
    parser.add_argument(
        "--config", type=Path, action="append", default=[], metavar="FILE",
        help="config TOML over the defaults (repeatable: later files override earlier ones)",
    )
    parser.add_argument(
        "--hold", type=_seconds("--hold", zero_ok=True), default=0.1, metavar="S",
        help="how long to hold the GPIO pins low before releasing them (default 0.1 s)",
    )
    parser.add_argument(
        "--timeout", type=_seconds("--timeout", zero_ok=False), default=0.5, metavar="S",
        help="how long to wait for the serial controller's acknowledgement (default 0.5 s)",
    )
    parser.set_defaults(func=run)


class MotorsNotStopped(Exception):
    """The motors could not be confirmed stopped; the message says which pins or port and why."""


def gpio_pins_low(pins: Sequence[int], *, hold_s: float, pin_factory: Any = None) -> dict[int, int]:
    """Drive every pin in ``pins`` low, hold it ``hold_s`` seconds, release it.

    Returns the level read back from each pin while it was held. Every pin is tried even
    if another fails; :class:`MotorsNotStopped` names each pin that could not be driven low.
    ``pin_factory`` is gpiozero's (``None``: ``Device.pin_factory``, which
    ``GPIOZERO_PIN_FACTORY`` selects).
    """
    from gpiozero import Device, DigitalOutputDevice
    from gpiozero.exc import GPIOZeroError

    if pin_factory is None:
        with warnings.catch_warnings(record=True) as fallbacks:  # gpiozero warns per factory it skips
            warnings.simplefilter("always")
            try:
                Device.ensure_pin_factory()
            except (GPIOZeroError, ImportError, OSError, RuntimeError) as exc:
                tried = "".join(f"; {w.message}" for w in fallbacks)
                raise MotorsNotStopped(f"GPIO {_pin_list(pins)}: gpiozero has no pin factory: {exc}{tried}") from exc
    devices = []
    problems = []
    levels: dict[int, int] = {}
    try:
        for pin in pins:
            try:
                devices.append((pin, DigitalOutputDevice(pin, initial_value=False, pin_factory=pin_factory)))
            except (GPIOZeroError, OSError) as exc:
                problems.append(f"GPIO{pin}: {exc}")
        for pin, device in devices:
            try:
                levels[pin] = int(device.value)
            except (GPIOZeroError, OSError) as exc:
                problems.append(f"GPIO{pin}: cannot read it back: {exc}")
                continue
            if levels[pin]:
                problems.append(f"GPIO{pin}: reads high after being driven low")
        time.sleep(hold_s)
    finally:
        for pin, device in devices:
            try:
                device.close()
            except (GPIOZeroError, OSError) as exc:
                problems.append(f"GPIO{pin}: releasing it failed: {exc}")
    if problems:
        raise MotorsNotStopped("; ".join(problems))
    return levels


def serial_stop(url: str, *, baudrate: int, timeout_s: float) -> int:
    """Send the stop frame on ``url`` and wait up to ``timeout_s`` for the controller to
    acknowledge both wheels at zero. Returns the number of frames sent."""
    from drivers.errors import DriverConfigError, MotorError
    from drivers.serial_motors import SerialMotors

    try:
        motors = SerialMotors(url, baudrate=baudrate, ack_timeout_s=timeout_s)
    except (DriverConfigError, MotorError) as exc:
        raise MotorsNotStopped(f"serial motor controller on {url!r}: {exc}") from exc
    try:
        motors.stop()
        # the link is lost after ack_timeout_s without an acknowledgement; this bounds the rest
        deadline = time.monotonic() + 2 * timeout_s
        while motors.applied != (0.0, 0.0):
            if not motors.link_ok:
                raise MotorsNotStopped(
                    f"serial motor controller on {url!r} did not confirm the stop: {motors.lost_reason} "
                    "(its own heartbeat watchdog stops the wheels when the frames stop)"
                )
            if time.monotonic() > deadline:
                raise MotorsNotStopped(f"serial motor controller on {url!r}: no acknowledgement of the stop in {timeout_s:g} s")
            time.sleep(0.002)
        return motors.stats.frames_sent
    finally:
        motors.close()  # sends one more stop frame


def _pin_list(pins: Sequence[int]) -> str:
    return ", ".join(str(p) for p in pins)


def motors_off(cfg: Any, *, hold_s: float, timeout_s: float, pin_factory: Any = None) -> str:
    """Stop the motors ``cfg.drivers`` names; returns what was done, raises :class:`MotorsNotStopped`."""
    d = cfg.drivers
    if d.motors == "sim":
        return "motors are 'sim': nothing to stop"
    if d.motors == "gpio":
        pins = [*d.left_motor_pins, *d.right_motor_pins]
        gpio_pins_low(pins, hold_s=hold_s, pin_factory=pin_factory)
        return f"GPIO {_pin_list(pins)} driven low, held {hold_s:g} s and released"
    if d.motors == "serial":
        serial_stop(d.serial_url, baudrate=d.serial_baudrate, timeout_s=timeout_s)
        return f"stop acknowledged by the controller on {d.serial_url}"
    raise UsageError(f"`drivers.motors` must be one of 'gpio', 'serial', 'sim'; got {d.motors!r}")


def run(args: argparse.Namespace) -> int:
    from robot.config import load_config

    cfg = load_config(args.config or None)  # a bad config is a ConfigError: status 2, one line
    try:
        done = motors_off(cfg, hold_s=args.hold, timeout_s=args.timeout)
    except MotorsNotStopped as exc:
        print(f"robot: error: motors-off: {exc}", file=sys.stderr)
        return 1
    print(f"motors-off: {done}")
    return 0
