"""The hardware boundary: one protocol per device kind, a real driver and a fake twin for each.

``drivers`` imports nothing of ``robot``. Hardware libraries (picamera2, lgpio, mujoco) are
imported lazily inside the driver that needs them, so this package imports on any machine.
"""
