"""Control: the predefined controls U, the arbiter, path tracking, and the wheel mapping.

The arbiter picks one command from candidates in fixed priority: safety stop > evasion >
path tracking > plan (docs/safety.md). Safety needs no model to work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from robot.config import ControlConfig, RobotConfig
from robot.state import Command, PathEstimate, SafetyVerdict


@dataclass(frozen=True, slots=True)
class Control:
    """One predefined control: a (linear, angular) speed pair."""

    name: str
    linear_m_s: float
    angular_rad_s: float


def predefined_controls(cfg: ControlConfig) -> dict[str, Control]:
    """The set U of paper 000 section II.B: forward, slow, veer, spin, reverse, stop."""
    veer = min(1.0, cfg.max_angular_rad_s)
    spin = min(2.0, cfg.max_angular_rad_s)
    controls = [
        Control("forward", cfg.cruise_m_s, 0.0),
        Control("slow", cfg.slow_m_s, 0.0),
        Control("veer_left", cfg.slow_m_s, veer),
        Control("veer_right", cfg.slow_m_s, -veer),
        Control("spin_left", 0.0, spin),
        Control("spin_right", 0.0, -spin),
        Control("reverse", -cfg.slow_m_s, 0.0),
        Control("stop", 0.0, 0.0),
    ]
    return {c.name: c for c in controls}


def wheel_duties(linear_m_s: float, angular_rad_s: float, robot: RobotConfig) -> tuple[float, float]:
    """Differential-drive inverse kinematics to normalised duties in [-1, 1] per wheel.

    Wheel ground speeds ``v -/+ w * B / 2`` become duties by the wheel's full-duty speed and
    its trim; a non-zero duty is lifted past the motor dead band, ``d' = sign(d) * (db + (1 -
    db) * |d|)``; if a wheel saturates both are scaled together so the curvature is kept.
    """
    half_base = robot.wheel_base_m / 2
    speeds = (linear_m_s - angular_rad_s * half_base, linear_m_s + angular_rad_s * half_base)
    raw = [speeds[0] / robot.max_wheel_speed_m_s * robot.trim_left, speeds[1] / robot.max_wheel_speed_m_s * robot.trim_right]
    peak = max(abs(raw[0]), abs(raw[1]))
    if peak > 1.0:
        raw = [r / peak for r in raw]
    db = robot.motor_dead_band
    out = []
    for duty in raw:
        if abs(duty) < 1e-4:
            out.append(0.0)
        else:
            out.append(math.copysign(min(1.0, db + (1.0 - db) * abs(duty)), duty))
    return out[0], out[1]


class PathTracker:
    """Pure pursuit on the tape's look-ahead point, slowed on curves, with a short hold."""

    def __init__(self, cfg: ControlConfig) -> None:
        self.cfg = cfg
        self._last: Command | None = None
        self._last_found_t: float | None = None

    def propose(self, now: float, path: PathEstimate | None) -> Command | None:
        cfg = self.cfg
        if path is not None and path.found:
            v = cfg.cruise_m_s / (1.0 + cfg.curvature_slowdown * abs(path.curvature_1_m))
            w = max(-cfg.max_angular_rad_s, min(cfg.max_angular_rad_s, v * path.curvature_1_m))
            if abs(w) == cfg.max_angular_rad_s and path.curvature_1_m != 0:
                v = abs(w / path.curvature_1_m)
            self._last = Command(now, v, w, "path", "follow", input_t=path.t)
            self._last_found_t = now
            return self._last
        if self._last is not None and self._last_found_t is not None and now - self._last_found_t <= cfg.path_hold_s:
            last = self._last
            return Command(now, last.linear_m_s, last.angular_rad_s, "path", "hold", input_t=last.input_t)
        return None


#: safety reasons that are about the space ahead only: an operator may still back away or
#: turn on the spot (slowly) while they hold; every other reason stops everything
AHEAD_ONLY_REASONS = frozenset({"obstacle", "no_echo"})


class Arbiter:
    """Fixed priority: safety > operator > evasion > path > plan; nothing proposed means stop.

    An operator's command (tele-operation) outranks the autonomous behaviours but never safety.
    While the only stop reasons are about the space ahead (:data:`AHEAD_ONLY_REASONS`), an
    operator command that does not go forward passes, capped at ``slow_m_s`` backwards, so a
    robot stopped in front of a wall can be backed out of it."""

    def __init__(self, cfg: ControlConfig) -> None:
        self.cfg = cfg
        self._linear = 0.0
        self._t: float | None = None

    def decide(
        self,
        now: float,
        verdict: SafetyVerdict,
        *,
        evasion: Command | None = None,
        path: Command | None = None,
        plan: Command | None = None,
        operator: Command | None = None,
    ) -> Command:
        if verdict.stop:
            command = Command(now, 0.0, 0.0, "safety", verdict.reasons[0])
            if operator is not None and operator.linear_m_s <= 0.0 and set(verdict.reasons) <= AHEAD_ONLY_REASONS:
                command = self._backing(now, operator)
        elif operator is not None:
            command = self._backing(now, operator) if operator.linear_m_s < 0.0 else self._limit(now, operator, verdict)
        else:
            chosen = evasion or path or plan
            if chosen is None:
                command = Command(now, 0.0, 0.0, "idle", "no_path")
            else:
                command = self._limit(now, chosen, verdict)
        self._linear = command.linear_m_s
        self._t = now
        return command

    def _backing(self, now: float, command: Command) -> Command:
        """An operator's reverse or turn-on-the-spot command, capped at ``slow_m_s`` backwards
        (the sonar looks forward only: backing up is blind) and the angular limit."""
        v = max(command.linear_m_s, -self.cfg.slow_m_s)
        w = min(max(command.angular_rad_s, -self.cfg.max_angular_rad_s), self.cfg.max_angular_rad_s)
        return Command(now, v, w, command.source, command.reason, command.input_t)

    def _limit(self, now: float, command: Command, verdict: SafetyVerdict) -> Command:
        """Cap the forward speed by the free space ahead and the acceleration limit."""
        v = command.linear_m_s
        w = command.angular_rad_s
        cap = verdict.speed_cap_m_s
        if cap is not None and v > cap:
            w *= cap / v
            v = cap
        if v > self._linear:
            elapsed = max(0.0, now - self._t) if self._t is not None else 0.0
            v_max = self._linear + self.cfg.max_accel_m_s2 * elapsed
            if v > v_max:
                w *= v_max / v if v > 0 else 1.0
                v = v_max
        return Command(now, v, w, command.source, command.reason, command.input_t)
