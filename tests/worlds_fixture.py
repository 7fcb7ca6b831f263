"""A small world for closed-loop tests: one room, a straight tape, a crate that stays put
unless a test pins it (the `room` fixture of conftest.py writes it to a file)."""

ROOM = """
name = "test room"
[[rooms]]
name = "Lab"
footprint = [0.0, 0.0, 4.5, 3.0]
[path]
points = [[0.5, 1.5], [4.0, 1.5]]
width_m = 0.05
colour = [0.10, 0.35, 0.90]
[[obstacles]]
name = "crate"
class = "box"
shape = "box"
size_m = [0.3, 0.3, 0.4]
at = [2.0, 2.6]
waypoints = [[2.5, 2.6]]
speed_m_s = 0.1
start_s = 100000.0
[start]
at = [0.5, 1.5]
yaw_deg = 0.0
[goal]
name = "end"
at = [4.0, 1.5]
radius_m = 0.3
"""
