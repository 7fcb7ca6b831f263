"""MJCF (MuJoCo's XML model format) for a world and the robot, built with ElementTree.

Pure text generation, no MuJoCo import: :func:`build_mjcf` returns the XML and the names the
engine needs (geom labels for segmentation, robot geoms, moving-obstacle mocap bodies).

What the model holds (element reference: https://mujoco.readthedocs.io/en/stable/XMLreference.html):

- one collision plane ``floor`` (hidden, geom group 4) and one visual plane per room with
  the room's floor texture (group 3, no contacts);
- walls as boxes, each shared wall once, door gaps left out; each side that faces a room
  carries a textured plane just in front of the box, so each room shows its own texture;
- the tape as thin flat boxes along the polyline, visual only (contype = conaffinity = 0,
  group 2);
- static obstacles as world geoms, moving ones as mocap bodies the engine moves by time;
  boxes and bins are drawn as their collision shape, chairs and people as parts inside it
  (:data:`CLASS_PARTS`: seat, legs and backrest; legs, body, arms and head), with the
  collision shape itself hidden (group 4) so the camera and the sonar see the parts;
- the robot: a free-joint chassis box, two wheels on hinge joints driven by velocity
  servos behind a first-order filter (``dyntype="filterexact"``: the motor lag), a
  frictionless caster sphere (``condim=1``), the camera and the sonar site.

Contacts: world geoms have ``contype=1 conaffinity=2``, robot geoms ``contype=2
conaffinity=1``, so only robot-world pairs collide. Rendering is kept cheap with
``<quality shadowsize="0" offsamples="0"/>``, no skybox and no reflections.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

from drivers.sim.body import RobotBody
from drivers.sim.world import WALL_THICKNESS_M, Obstacle, Wall, WorldSpec

#: segmentation classes of :meth:`SimWorld.render_labels`; obstacle classes outside this
#: table are labelled "other"
LABELS: dict[str, int] = {
    "background": 0,
    "floor": 1,
    "tape": 2,
    "wall": 3,
    "robot": 4,
    "box": 5,
    "bin": 6,
    "chair": 7,
    "person": 8,
    "other": 9,
}

#: geom groups: what the camera draws (0-3) and what the sonar may see (0 and 3)
GROUP_WORLD = 0  # walls and obstacles
GROUP_ROBOT = 1
GROUP_TAPE = 2
GROUP_FLOOR = 3  # visual floor per room
GROUP_CONTACT_FLOOR = 4  # the hidden collision plane
GROUP_CONTACT_HULL = 4  # hidden collision shapes of obstacles drawn as parts

ROBOT_BODY = "robot"
CAMERA = "robot_camera"
SONAR_SITE = "sonar"
FLOOR_GEOM = "floor"
LEFT_MOTOR = "motor_left"
RIGHT_MOTOR = "motor_right"
TIMESTEP_S = 0.002

#: wheel servo gain (N m per rad/s of speed error) and torque limit (N m) of each motor
WHEEL_KV = 0.5
WHEEL_TORQUE_MAX_NM = 0.4
WHEEL_WIDTH_M = 0.02
WHEEL_MASS_KG = 0.05
CASTER_RADIUS_M = 0.015
#: the chassis' centre of mass sits this far behind the axle (battery over the caster)
COM_BEHIND_AXLE_M = 0.03
#: gap between the floor and the chassis underside
CHASSIS_CLEARANCE_M = 0.012
#: side of a texture tile in pixels, and the rendering grid of planes (the third plane size):
#: a coarse grid and small textures keep software (llvmpipe) rendering near 2-3 ms a frame
TEXTURE_PX = 64
PLANE_GRID_M = 1.0

_WORLD_CONTACT = {"contype": "1", "conaffinity": "2"}
_ROBOT_CONTACT = {"contype": "2", "conaffinity": "1"}
_NO_CONTACT = {"contype": "0", "conaffinity": "0"}


@dataclass(frozen=True, slots=True)
class MjcfWorld:
    """The MJCF text and the names the engine looks up in the compiled model."""

    xml: str
    #: geom name -> segmentation label (:data:`LABELS`)
    geom_labels: dict[str, int]
    #: geom name -> what it is for collision reports: "wall" or the obstacle's name
    geom_objects: dict[str, str]
    #: robot geom names (chassis, wheels, caster)
    robot_geoms: tuple[str, ...]
    #: mocap body names of the moving obstacles, in the order of ``spec.moving_obstacles``
    mover_bodies: tuple[str, ...]


def label_for_class(cls: str) -> int:
    """The segmentation label of an obstacle class (unknown classes are "other")."""
    if cls in LABELS and LABELS[cls] >= LABELS["box"]:
        return LABELS[cls]
    return LABELS["other"]


def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _sub(parent: ET.Element, tag: str, **attrs: str) -> ET.Element:
    return ET.SubElement(parent, tag, attrs)


def _material_name(kind: str, texture: str) -> str:
    return f"{kind}_{texture}"


def _add_texture_materials(asset: ET.Element, kind: str, names: set[str], spec: WorldSpec) -> None:
    """One builtin texture and material per preset used, for walls or floors."""
    for name in sorted(names):
        preset = spec.texture(name)
        attrs = {
            "name": _material_name(kind, name), "type": "2d", "builtin": preset.builtin,
            "rgb1": _f(*preset.rgb1), "rgb2": _f(*preset.rgb2), "width": str(TEXTURE_PX), "height": str(TEXTURE_PX),
        }
        if preset.mark != "none":
            attrs["mark"] = preset.mark
            attrs["markrgb"] = _f(*preset.markrgb)
        if preset.random > 0:
            attrs["random"] = _f(preset.random)
        _sub(asset, "texture", **attrs)
        # with texuniform a plane shows one texture tile per 2 / texrepeat metres
        _sub(asset, "material", name=_material_name(kind, name), texture=_material_name(kind, name),
             texrepeat=_f(2 / preset.repeat_m[0], 2 / preset.repeat_m[1]), texuniform="true",
             specular="0.05", shininess="0.1", reflectance="0")
        if kind == "wall":
            _sub(asset, "material", name=_material_name("wallcore", name), rgba=_f(*preset.rgb1, 1.0),
                 specular="0.05", shininess="0.1", reflectance="0")


def _wall_geoms(parent: ET.Element, k: int, wall: Wall, textures: dict[str, str]) -> list[str]:
    """One full-thickness box per wall piece (contacts, plain colour) and, on each side that
    faces a room, a textured plane 1 mm in front of the box face.

    MuJoCo maps 2-D textures onto box faces by their x-y projection, which smears them down
    a vertical face; a vertical plane maps them properly.
    """
    low, high = wall.rooms
    half_len = (wall.hi - wall.lo) / 2
    mid = (wall.lo + wall.hi) / 2
    h = wall.height_m
    half_t = WALL_THICKNESS_M / 2
    core_room = low if low is not None else high
    assert core_room is not None
    name = f"wall/{k}"
    if wall.axis == "x":
        pos, size = (mid, wall.c, h / 2), (half_len, half_t, h / 2)
    else:
        pos, size = (wall.c, mid, h / 2), (half_t, half_len, h / 2)
    _sub(parent, "geom", name=name, type="box", pos=_f(*pos), size=_f(*size),
         material=_material_name("wallcore", textures[core_room]), group=str(GROUP_WORLD), **_WORLD_CONTACT)
    names = [name]
    for side, room in ((-1, low), (+1, high)):
        if room is None:
            continue
        offset = side * (half_t + 0.001)
        # plane normal (local z) points into the room: x along the wall, y up
        if wall.axis == "x":
            face_pos, xyaxes = (mid, wall.c + offset, h / 2), (-side, 0, 0, 0, 0, 1)
        else:
            face_pos, xyaxes = (wall.c + offset, mid, h / 2), (0, side, 0, 0, 0, 1)
        face = f"{name}/{'lo' if side < 0 else 'hi'}"
        _sub(parent, "geom", name=face, type="plane", pos=_f(*face_pos), size=_f(half_len, h / 2, PLANE_GRID_M),
             xyaxes=_f(*xyaxes), material=_material_name("wall", textures[room]), group=str(GROUP_WORLD),
             **_NO_CONTACT)
        names.append(face)
    return names


#: fraction of texels that carry the obstacle's surface marks (print, weave, scuffs)
OBSTACLE_MARK_FRACTION = 0.3


def _obstacle_material(obstacle: Obstacle) -> str:
    return f"obstacle/{obstacle.name}"


def _add_obstacle_materials(asset: ET.Element, spec: WorldSpec) -> None:
    """Real obstacles are not flat colours: each gets a cube texture of its colour with
    darker random marks (cardboard print, fabric weave, scuffs), seeded by MuJoCo's builtin."""
    for obstacle in spec.obstacles:
        r, g, b = obstacle.colour
        name = _obstacle_material(obstacle)
        _sub(asset, "texture", name=name, type="cube", builtin="flat", mark="random",
             random=_f(OBSTACLE_MARK_FRACTION), width="32", height="32",
             rgb1=_f(r, g, b), markrgb=_f(r * 0.55, g * 0.55, b * 0.55))
        _sub(asset, "material", name=name, texture=name, specular="0.05")


#: the obstacle classes drawn as parts inside their collision shape (see :func:`_parts`)
CLASS_PARTS: tuple[str, ...] = ("chair", "person")


def _chair_parts(sx: float, sy: float, sz: float) -> list[dict[str, str]]:
    """A chair inside its ``sx`` x ``sy`` x ``sz`` box, backrest on the -x side: four legs,
    a seat at about 0.45 m (scaled down for low boxes) and a backrest up to the full height."""
    seat_z = min(0.46, 0.55 * sz)
    seat_t, leg, back_t = 0.04, 0.018, 0.035
    parts = [{"type": "box", "pos": _f(0, 0, seat_z - seat_t / 2), "size": _f(sx / 2, sy / 2, seat_t / 2)}]
    for ix in (-1, 1):
        for iy in (-1, 1):
            parts.append({"type": "box", "pos": _f(ix * (sx / 2 - leg), iy * (sy / 2 - leg), (seat_z - seat_t) / 2),
                          "size": _f(leg, leg, (seat_z - seat_t) / 2)})
    back_h = sz - seat_z
    parts.append({"type": "box", "pos": _f(-sx / 2 + back_t / 2, 0, seat_z + back_h / 2),
                  "size": _f(back_t / 2, sy / 2, back_h / 2)})
    return parts


def _person_parts(r: float, h: float) -> list[dict[str, str]]:
    """A standing person inside a cylinder of radius ``r`` and height ``h``, facing +x: two
    legs, a body, two arms hanging beside it and a head."""
    hip, shoulder = 0.47 * h, 0.80 * h
    head_r = min(0.11, 0.065 * h)
    leg_r, arm_r = 0.33 * r, 0.16 * r
    parts = [{"type": "cylinder", "pos": _f(0, side * 0.42 * r, hip / 2), "size": _f(leg_r, hip / 2)}
             for side in (-1, 1)]
    parts.append({"type": "box", "pos": _f(0, 0, (hip + shoulder) / 2),
                  "size": _f(0.45 * r, 0.66 * r, (shoulder - hip) / 2)})
    parts += [{"type": "cylinder", "pos": _f(0, side * (0.66 * r + arm_r), (0.52 * h + shoulder) / 2),
               "size": _f(arm_r, (shoulder - 0.52 * h) / 2)} for side in (-1, 1)]
    parts.append({"type": "sphere", "pos": _f(0, 0, min(h - head_r, shoulder + 0.035 * h + head_r)), "size": _f(head_r)})
    return parts


def _parts(obstacle: Obstacle) -> list[dict[str, str]]:
    """The visual parts of an obstacle of a :data:`CLASS_PARTS` class, in its local frame
    (origin at its centre on the floor), or ``[]`` when it is drawn as its collision shape
    (other classes, or a chair that is not a box or a person that is not a cylinder)."""
    height = obstacle.height_m
    assert height is not None
    if obstacle.cls == "chair" and obstacle.shape == "box" and obstacle.size_m is not None:
        sx, sy, _ = obstacle.size_m
        return _chair_parts(sx, sy, height)
    if obstacle.cls == "person" and obstacle.shape == "cylinder" and obstacle.radius_m is not None:
        return _person_parts(obstacle.radius_m, height)
    return []


def _obstacle_geom(parent: ET.Element, obstacle: Obstacle, local: bool) -> list[str]:
    """Add an obstacle's geoms under ``parent`` (the world, or its mocap body when ``local``)
    and return their names: the collision shape ``obstacle/NAME`` first, then its parts."""
    name = f"obstacle/{obstacle.name}"
    height = obstacle.height_m
    assert height is not None
    x, y = (0.0, 0.0) if local else obstacle.at
    parts = _parts(obstacle)
    attrs = {
        "name": name, "pos": _f(x, y, height / 2), "material": _obstacle_material(obstacle),
        "group": str(GROUP_CONTACT_HULL if parts else GROUP_WORLD), **_WORLD_CONTACT,
    }
    if obstacle.shape == "box":
        assert obstacle.size_m is not None
        sx, sy, sz = obstacle.size_m
        attrs.update(type="box", size=_f(sx / 2, sy / 2, sz / 2))
    else:
        assert obstacle.radius_m is not None
        attrs.update(type="cylinder", size=_f(obstacle.radius_m, height / 2))
    if not local:
        attrs["euler"] = _f(0, 0, obstacle.yaw_deg)
    _sub(parent, "geom", **attrs)
    names = [name]
    if parts:
        holder = parent if local else _sub(parent, "body", name=name, pos=_f(x, y, 0), euler=_f(0, 0, obstacle.yaw_deg))
        for k, part in enumerate(parts):
            names.append(f"{name}/part{k}")
            _sub(holder, "geom", name=names[-1], material=_obstacle_material(obstacle), group=str(GROUP_WORLD),
                 **_NO_CONTACT, **part)
    return names


def _robot(worldbody: ET.Element, spec: WorldSpec, body: RobotBody) -> tuple[str, ...]:
    """The differential-drive robot; the body frame's origin is the axle midpoint."""
    r = body.wheel_radius_m
    yaw = spec.start.yaw_rad
    robot = _sub(worldbody, "body", name=ROBOT_BODY, pos=_f(*spec.start.at, r),
                 quat=_f(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)))
    _sub(robot, "freejoint", name=ROBOT_BODY)
    chassis_z = -r + CHASSIS_CLEARANCE_M + body.chassis_height_m / 2
    chassis_mass = max(body.mass_kg - 2 * WHEEL_MASS_KG, 0.1)
    lx, ly, lz = body.chassis_length_m, body.chassis_width_m, body.chassis_height_m
    _sub(robot, "inertial", pos=_f(-COM_BEHIND_AXLE_M, 0, chassis_z), mass=_f(chassis_mass),
         diaginertia=_f(chassis_mass * (ly**2 + lz**2) / 12, chassis_mass * (lx**2 + lz**2) / 12,
                        chassis_mass * (lx**2 + ly**2) / 12))
    common = {"group": str(GROUP_ROBOT), **_ROBOT_CONTACT}
    _sub(robot, "geom", name="robot/chassis", type="box", pos=_f(0, 0, chassis_z),
         size=_f(lx / 2, ly / 2, lz / 2), rgba="0.15 0.15 0.17 1", mass="0", **common)
    _sub(robot, "geom", name="robot/caster", type="sphere", size=_f(CASTER_RADIUS_M),
         pos=_f(-(lx / 2 - CASTER_RADIUS_M), 0, -r + CASTER_RADIUS_M), condim="1", priority="1",
         rgba="0.6 0.6 0.6 1", mass="0", **common)
    pitch = math.radians(body.camera_pitch_deg)
    # MuJoCo cameras look along their -z with +y up: x = robot's right, y = up tilted forward
    _sub(robot, "camera", name=CAMERA, pos=_f(body.camera_x_m, 0, body.camera_height_m - r),
         xyaxes=_f(0, -1, 0, math.sin(pitch), 0, math.cos(pitch)), fovy=_f(body.camera_vfov_deg))
    _sub(robot, "site", name=SONAR_SITE, pos=_f(body.sonar_x_m, 0, body.sonar_height_m - r),
         size="0.005", group="5")
    names = ["robot/chassis", "robot/caster"]
    for side, sign in (("left", 1), ("right", -1)):
        wheel = _sub(robot, "body", name=f"wheel_{side}", pos=_f(0, sign * body.wheel_base_m / 2, 0))
        _sub(wheel, "joint", name=f"wheel_{side}", type="hinge", axis="0 1 0", damping="0.0005",
             armature="0.0005")
        _sub(wheel, "geom", name=f"robot/wheel_{side}", type="cylinder",
             size=_f(r, WHEEL_WIDTH_M / 2), zaxis="0 1 0", mass=_f(WHEEL_MASS_KG),
             friction="1.0 0.005 0.0001", rgba="0.05 0.05 0.05 1", **common)
        names.append(f"robot/wheel_{side}")
    return tuple(names)


def build_mjcf(spec: WorldSpec, body: RobotBody) -> MjcfWorld:
    """The MJCF model of ``spec`` with the robot ``body`` at the start pose."""
    x0, y0, x1, y1 = spec.bounds
    diag = math.hypot(x1 - x0, y1 - y0)
    extent = max(diag / 2, 1.0)
    root = ET.Element("mujoco", model=f"world {spec.name}")
    _sub(root, "compiler", angle="degree", autolimits="true")
    _sub(root, "option", timestep=_f(TIMESTEP_S), integrator="implicitfast")
    _sub(root, "statistic", extent=_f(extent), center=_f((x0 + x1) / 2, (y0 + y1) / 2, 0.5))
    visual = _sub(root, "visual")
    _sub(visual, "global", offwidth=str(body.camera_width_px), offheight=str(body.camera_height_px))
    _sub(visual, "quality", shadowsize="0", offsamples="0")
    # znear/zfar are in units of the extent: 2 cm near plane, far plane beyond the whole world
    _sub(visual, "map", znear=_f(0.02 / extent), zfar=_f((diag + 5.0) / extent))
    _sub(visual, "headlight", ambient="0.32 0.32 0.32", diffuse="0.22 0.22 0.22", specular="0 0 0")

    asset = _sub(root, "asset")
    _add_texture_materials(asset, "wall", {r.wall_texture for r in spec.rooms}, spec)
    _add_texture_materials(asset, "floor", {r.floor_texture for r in spec.rooms}, spec)
    _add_obstacle_materials(asset, spec)
    _sub(asset, "material", name="tape", rgba=_f(*spec.path.colour, 1.0), specular="0.1",
         shininess="0.2", reflectance="0")

    labels: dict[str, int] = {}
    objects: dict[str, str] = {}
    world = _sub(root, "worldbody")
    # two directional lights from different sides (walls facing different ways get different
    # shades) plus the headlight's ambient; spot lights per room cost ~0.3 ms a frame each
    centre = _f((x0 + x1) / 2, (y0 + y1) / 2, 5)
    _sub(world, "light", name="sun", type="directional", dir="0.35 0.25 -1", pos=centre,
         diffuse="0.45 0.45 0.45", specular="0.05 0.05 0.05", castshadow="false")
    _sub(world, "light", name="fill", type="directional", dir="-0.4 -0.3 -0.6", pos=centre,
         diffuse="0.2 0.2 0.2", specular="0 0 0", castshadow="false")

    _sub(world, "geom", name=FLOOR_GEOM, type="plane", size=_f(extent + 5, extent + 5, 0.1),
         pos=_f((x0 + x1) / 2, (y0 + y1) / 2, 0), group=str(GROUP_CONTACT_FLOOR), rgba="0.5 0.5 0.5 1",
         friction="1.0 0.005 0.0001", **_WORLD_CONTACT)
    labels[FLOOR_GEOM] = LABELS["floor"]
    for room in spec.rooms:
        cx, cy = room.centre
        sx, sy = room.size_m
        name = f"floor/{room.name}"
        _sub(world, "geom", name=name, type="plane", pos=_f(cx, cy, 0), size=_f(sx / 2, sy / 2, PLANE_GRID_M),
             material=_material_name("floor", room.floor_texture), group=str(GROUP_FLOOR), **_NO_CONTACT)
        labels[name] = LABELS["floor"]

    textures = {r.name: r.wall_texture for r in spec.rooms}
    for k, wall in enumerate(spec.walls):
        for name in _wall_geoms(world, k, wall, textures):
            labels[name] = LABELS["wall"]
            objects[name] = "wall"

    points = spec.path.points
    half_w = spec.path.width_m / 2
    tape_half_h = 0.0005
    for i, (a, b) in enumerate(zip(points, points[1:], strict=False)):
        length = math.dist(a, b)
        if length <= 0:
            continue
        ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
        # overlap neighbouring pieces by half the width so the joints of a curve stay closed
        ext_a = half_w if i > 0 else 0.0
        ext_b = half_w if i < len(points) - 2 else 0.0
        ax, ay = a[0] - ux * ext_a, a[1] - uy * ext_a
        bx, by = b[0] + ux * ext_b, b[1] + uy * ext_b
        name = f"tape/{i}"
        _sub(world, "geom", name=name, type="box", pos=_f((ax + bx) / 2, (ay + by) / 2, tape_half_h + 0.0001),
             size=_f(math.hypot(bx - ax, by - ay) / 2, half_w, tape_half_h),
             euler=_f(0, 0, math.degrees(math.atan2(uy, ux))), material="tape",
             group=str(GROUP_TAPE), **_NO_CONTACT)
        labels[name] = LABELS["tape"]

    movers: list[str] = []
    for obstacle in spec.obstacles:
        if obstacle.moving:
            body_name = f"mover/{obstacle.name}"
            mover = _sub(world, "body", name=body_name, mocap="true", pos=_f(*obstacle.at, 0),
                         euler=_f(0, 0, obstacle.yaw_deg))
            names = _obstacle_geom(mover, obstacle, local=True)
            movers.append(body_name)
        else:
            names = _obstacle_geom(world, obstacle, local=False)
        for name in names:
            labels[name] = label_for_class(obstacle.cls)
            objects[name] = obstacle.name

    robot_geoms = _robot(world, spec, body)
    for name in robot_geoms:
        labels[name] = LABELS["robot"]

    actuators = _sub(root, "actuator")
    ctrl_max = 1.5 * body.max_wheel_speed_m_s * (1 + abs(body.motor_asymmetry)) / body.wheel_radius_m
    for side, motor in (("left", LEFT_MOTOR), ("right", RIGHT_MOTOR)):
        # act' = (ctrl - act) / lag (exact discretisation); torque = kv * (act - qvel)
        _sub(actuators, "general", name=motor, joint=f"wheel_{side}", dyntype="filterexact",
             dynprm=_f(body.motor_lag_s), gaintype="fixed", gainprm=_f(WHEEL_KV),
             biastype="affine", biasprm=_f(0, 0, -WHEEL_KV), ctrlrange=_f(-ctrl_max, ctrl_max),
             forcerange=_f(-WHEEL_TORQUE_MAX_NM, WHEEL_TORQUE_MAX_NM))

    ET.indent(root)
    return MjcfWorld(
        xml=ET.tostring(root, encoding="unicode"),
        geom_labels=labels,
        geom_objects=objects,
        robot_geoms=robot_geoms,
        mover_bodies=tuple(movers),
    )
