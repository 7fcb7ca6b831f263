"""Physical description of the simulated robot: geometry, camera, sonar and motor model.

The firmware's own config builds one of these from its ``[robot]`` section, so the
simulated body and the perception geometry agree; the motor model's imperfections (dead
band, lag, asymmetry) are the simulator's and are *not* known exactly to the firmware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RobotBody:
    # chassis (a box), wheels and caster
    chassis_length_m: float = 0.18
    chassis_width_m: float = 0.14
    chassis_height_m: float = 0.06
    mass_kg: float = 1.2
    wheel_radius_m: float = 0.033
    #: distance between the wheel contact points
    wheel_base_m: float = 0.15
    #: wheel ground speed at full duty with no dead band, m/s
    max_wheel_speed_m_s: float = 0.6

    # camera (Pi Camera Module V2 in a full-field mode, lores stream)
    camera_height_m: float = 0.12
    #: downward pitch of the optical axis from horizontal
    camera_pitch_deg: float = 20.0
    #: forward offset of the camera from the axle midpoint
    camera_x_m: float = 0.07
    camera_width_px: int = 320
    camera_height_px: int = 240
    camera_hfov_deg: float = 62.2
    camera_vfov_deg: float = 48.8
    camera_fps: float = 30.0

    # HC-SR04, facing forward
    sonar_height_m: float = 0.08
    sonar_x_m: float = 0.09
    sonar_cone_deg: float = 15.0

    # motor model: duty below the dead band gives no torque; first-order lag to the target
    # speed; the right wheel runs `asymmetry` faster than the left for the same duty
    motor_dead_band: float = 0.12
    motor_lag_s: float = 0.08
    motor_asymmetry: float = 0.04

    def __post_init__(self) -> None:
        for name in (
            "chassis_length_m", "chassis_width_m", "chassis_height_m", "mass_kg",
            "wheel_radius_m", "wheel_base_m", "max_wheel_speed_m_s", "camera_height_m",
            "camera_hfov_deg", "camera_vfov_deg", "camera_fps", "sonar_height_m",
            "sonar_cone_deg", "motor_lag_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"RobotBody.{name} must be a finite number > 0; got {value!r}")
        if not 0.0 <= self.motor_dead_band < 0.5:
            raise ValueError(f"RobotBody.motor_dead_band must be in [0, 0.5); got {self.motor_dead_band!r}")
        if not -0.3 <= self.motor_asymmetry <= 0.3:
            raise ValueError(f"RobotBody.motor_asymmetry must be in [-0.3, 0.3]; got {self.motor_asymmetry!r}")

    @property
    def radius_m(self) -> float:
        """Radius of the circle that bounds the chassis in plan view."""
        return math.hypot(self.chassis_length_m, self.chassis_width_m) / 2
