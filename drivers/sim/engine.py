"""The simulated world: MuJoCo physics, the robot camera, the sonar model and ground truth.

:class:`SimWorld` owns one MuJoCo model built from a :class:`~drivers.sim.world.WorldSpec`
and a :class:`~drivers.sim.body.RobotBody`. It has no clock of its own: the fake twins
(:mod:`drivers.sim.fakes`) call :meth:`SimWorld.advance_to` with the time of the event they
are serving, so physics, moving obstacles and lighting follow whatever clock drives the
event loop (virtual in simulation, monotonic in real-time tests). Sim time starts at 0;
:meth:`SimWorld.sim_time_at` maps loop time to sim time.

MuJoCo is imported lazily, inside :class:`SimWorld`, after the OpenGL backend is chosen:
``MUJOCO_GL=egl`` (Mesa's EGL, headless) unless the caller set it, osmesa if EGL cannot
open a display, and a :class:`RenderError` naming the Debian packages when neither works.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
import os
import sys
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.errors import CameraUnavailable, DriverClosed, DriverConfigError
from drivers.sim.body import RobotBody
from drivers.sim.mjcf import (
    CAMERA,
    GROUP_FLOOR,
    GROUP_ROBOT,
    GROUP_TAPE,
    GROUP_WORLD,
    LABELS,
    LEFT_MOTOR,
    RIGHT_MOTOR,
    ROBOT_BODY,
    SONAR_SITE,
    MjcfWorld,
    build_mjcf,
)
from drivers.sim.world import Obstacle, WorldSpec, distance_to_polyline
from drivers.types import SONAR_MAX_RANGE_M, SONAR_MIN_RANGE_M

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "LABELS", "Collision", "ObstacleState", "RenderError", "SimWorld", "Truth",
    "GLSurface", "Offscreen", "choose_gl_backend", "open_gl_surface", "open_offscreen", "sonar_ray_directions",
    "wheel_target_speed_m_s",
]

#: a sonar return counts only if the angle between the ray and the surface normal is below
#: this; at grazing incidence a specular surface sends the echo away
SONAR_MAX_INCIDENCE_DEG = 50.0
#: clearance values are capped here (nothing nearer than this means "far")
CLEARANCE_MAX_M = 5.0
#: a contact with the same object that breaks for less than this continues one collision
COLLISION_GAP_S = 0.2
#: a walker walking round the robot goes up to this many times its speed, to catch up with its schedule
WALK_ROUND_PACE = 1.5
#: the first loop-to-sim time mapping may not jump further ahead than this
MAX_FIRST_JUMP_S = 60.0
#: how often :meth:`SimWorld.advance_to` samples the clearance for ``min_clearance_m``
CLEARANCE_SAMPLE_PERIOD_S = 0.05
#: wheel speed ripple (floor irregularities, motor cogging): relative one-sigma amplitude
#: by default, correlation time and update period of the Ornstein-Uhlenbeck process
WHEEL_NOISE_SIGMA = 0.01
WHEEL_NOISE_TAU_S = 0.5
WHEEL_NOISE_PERIOD_S = 0.02

_GL_PACKAGES = {"egl": "libegl1 libgl1-mesa-dri", "osmesa": "libosmesa6"}


class RenderError(CameraUnavailable):
    """No OpenGL backend could render offscreen (or the world was built with ``render=False``)."""


# ---------------------------------------------------------------------------------------
# OpenGL backend


def _egl_opens_a_display() -> bool:
    """True if Mesa/GLVND's EGL can initialise a display on a device (what mujoco.egl uses)."""
    try:
        egl = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
    except OSError:
        return False
    get_proc = egl.eglGetProcAddress
    get_proc.restype = ctypes.c_void_p
    get_proc.argtypes = [ctypes.c_char_p]
    query_ptr = get_proc(b"eglQueryDevicesEXT")
    display_ptr = get_proc(b"eglGetPlatformDisplayEXT")
    if not query_ptr or not display_ptr:
        return False
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_ptr)
    get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(display_ptr)
    egl.eglInitialize.restype = ctypes.c_uint
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
    egl.eglTerminate.argtypes = [ctypes.c_void_p]
    devices = (ctypes.c_void_p * 8)()
    count = ctypes.c_int(0)
    if not query_devices(8, devices, ctypes.byref(count)):
        return False
    egl_platform_device_ext = 0x313F
    major, minor = ctypes.c_int(), ctypes.c_int()
    for i in range(count.value):
        display = get_display(egl_platform_device_ext, devices[i], None)
        if display and egl.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
            egl.eglTerminate(display)
            return True
    return False


def _osmesa_loads() -> bool:
    try:
        ctypes.CDLL(ctypes.util.find_library("OSMesa") or "libOSMesa.so.8")
    except OSError:
        return False
    return True


def choose_gl_backend(
    env: MutableMapping[str, str] | None = None,
    *,
    egl_works: Callable[[], bool] = _egl_opens_a_display,
    osmesa_works: Callable[[], bool] = _osmesa_loads,
) -> str:
    """The ``MUJOCO_GL`` backend to use: the caller's choice, else EGL, else osmesa.

    Raises :class:`RenderError` naming the Debian packages to install when neither works.
    """
    env = os.environ if env is None else env
    chosen = env.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    if egl_works():
        return "egl"
    if osmesa_works():
        return "osmesa"
    raise RenderError(
        "no offscreen OpenGL for MuJoCo: EGL cannot open a display and OSMesa is missing; "
        f"install `apt install {_GL_PACKAGES['egl']}` (EGL) or `apt install {_GL_PACKAGES['osmesa']}` "
        "(osmesa), or build the world with render=False"
    )


@functools.cache
def _backend_for_this_process() -> str:
    return choose_gl_backend()


def _import_mujoco(render: bool) -> Any:
    """Import mujoco with ``MUJOCO_GL`` chosen first (mujoco reads it once, at import)."""
    if "mujoco" not in sys.modules:
        if render:
            os.environ.setdefault("MUJOCO_GL", _backend_for_this_process())
        else:
            os.environ.setdefault("MUJOCO_GL", "egl")
        backend = os.environ["MUJOCO_GL"].strip().lower()
        # with MUJOCO_GL=osmesa and no libOSMesa, `import mujoco` itself fails inside PyOpenGL
        if backend == "osmesa" and not _osmesa_loads():
            raise RenderError(
                "MUJOCO_GL='osmesa' but libOSMesa cannot be loaded; "
                f"install `apt install {_GL_PACKAGES['osmesa']}`, or unset MUJOCO_GL to use EGL")
    try:
        import mujoco
    except (ImportError, AttributeError, OSError) as exc:
        backend = os.environ.get("MUJOCO_GL", "")
        packages = _GL_PACKAGES.get(backend, _GL_PACKAGES["egl"])
        raise RenderError(
            f"importing mujoco with MUJOCO_GL={backend!r} failed ({type(exc).__name__}: {exc}); "
            f"install `apt install {packages}` or choose another MUJOCO_GL") from exc
    return mujoco


def _gl_context_class(backend: str) -> Any:
    """The GLContext class of MuJoCo's Python package for ``backend``."""
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        raise RenderError(f"`MUJOCO_GL` must be one of 'egl', 'osmesa', 'glfw' for offscreen rendering; got {backend!r}")
    return GLContext


class GLSurface:
    """A GL context of MuJoCo's Python package (``mujoco.egl``/``osmesa``/``glfw``) that
    :class:`Offscreen` renderers draw in, one model after another.

    With Mesa the first ``MjrContext`` made in a fresh GL context costs about 0.18 s, a later
    one in the same context about 0.02 s (measured with llvmpipe, docs/datasets.md): a job that
    renders many short-lived models (``robot dataset``, one model per episode) keeps one
    surface for all of them. Not thread-safe: GL contexts are current per thread.
    """

    def __init__(self, width: int, height: int, backend: str) -> None:
        self.width, self.height, self.backend = width, height, backend
        self._context: Any = _gl_context_class(backend)(width, height)

    def make_current(self) -> None:
        if self._context is None:
            raise RenderError("the GL surface is closed")
        self._context.make_current()

    @property
    def closed(self) -> bool:
        return self._context is None

    def close(self) -> None:
        """Free the GL context; safe to call twice."""
        context, self._context = self._context, None
        if context is not None:
            context.free()

    def __enter__(self) -> GLSurface:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class Offscreen:
    """A small offscreen renderer on MuJoCo's low-level API (``mjr_render``, ``mjr_readPixels``).

    It draws in its own GL context, made from the backend chosen here rather than the one
    ``mujoco.Renderer`` fixed when mujoco was first imported, so rendering does not depend
    on who imported mujoco first; or, given a :class:`GLSurface`, in that one, which it
    leaves open when it closes.
    """

    def __init__(self, mj: Any, model: Any, width: int, height: int, backend: str,
                 surface: GLSurface | None = None) -> None:
        self._surface: GLSurface | None = None
        self._owns_surface = surface is None
        self._mjr: Any = None
        self._mj = mj
        self.width, self.height = width, height
        opened = False
        try:
            self._surface = GLSurface(width, height, backend) if surface is None else surface
            self._surface.make_current()
            self._mjr = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_50)
            mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
            self._scene = mj.MjvScene(model, maxgeom=model.ngeom + 16)
            self._rect = mj.MjrRect(0, 0, width, height)
            self._model = model
            opened = True
        finally:
            if not opened:
                self.close()

    def render(self, data: Any, option: Any, camera: Any, *, segment: bool = False) -> np.ndarray:
        """(H, W, 3) uint8, top row first; with ``segment`` each geom is drawn in its id colour."""
        mj = self._mj
        if self._surface is None:
            raise RenderError("the offscreen renderer is closed")
        self._surface.make_current()
        mj.mjv_updateScene(self._model, data, option, None, camera, mj.mjtCatBit.mjCAT_ALL, self._scene)
        flags = self._scene.flags
        saved = flags.copy()
        if segment:
            flags[mj.mjtRndFlag.mjRND_SEGMENT] = 1
            flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mj.mjr_render(self._rect, self._scene, self._mjr)
        finally:
            flags[:] = saved
        pixels = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mj.mjr_readPixels(pixels, None, self._rect, self._mjr)
        return np.ascontiguousarray(pixels[::-1])  # OpenGL's first row is the bottom one

    def segment_geoms(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel of a segmentation render: (geom id or -1, MuJoCo object type or -1)."""
        ids = pixels[..., 0].astype(np.int32) | (pixels[..., 1].astype(np.int32) << 8) | (
            pixels[..., 2].astype(np.int32) << 16)
        n = self._scene.ngeom
        objid = np.full(n + 2, -1, dtype=np.int32)
        objtype = np.full(n + 2, -1, dtype=np.int32)
        for i in range(n):
            geom = self._scene.geoms[i]
            if geom.segid >= 0:
                objid[geom.segid + 1] = geom.objid
                objtype[geom.segid + 1] = geom.objtype
        ids = np.minimum(ids, n + 1)
        return objid[ids], objtype[ids]

    def close(self) -> None:
        """Free the model's GL resources, and the GL context if it is this renderer's own."""
        surface, self._surface = self._surface, None
        mjr, self._mjr = self._mjr, None
        try:
            if mjr is not None and surface is not None and not surface.closed:
                surface.make_current()
                mjr.free()
        finally:
            if surface is not None and self._owns_surface:
                surface.close()


# ---------------------------------------------------------------------------------------
# small pure models


def wheel_target_speed_m_s(duty: float, max_speed_m_s: float, dead_band: float) -> float:
    """Motor model: the ground speed a wheel settles to for a normalised ``duty`` in [-1, 1].

    Below the dead band the motor does not turn; above it the speed rises linearly to
    ``max_speed_m_s`` at full duty: ``sign(d) * v_max * (|d| - db) / (1 - db)``.
    """
    magnitude = abs(duty)
    if magnitude <= dead_band:
        return 0.0
    return math.copysign(max_speed_m_s * (magnitude - dead_band) / (1.0 - dead_band), duty)


def sonar_ray_directions(cone_deg: float) -> np.ndarray:
    """Unit ray directions (N, 3) in the sensor frame (x forward) that sample the cone:
    the axis, a ring of 4 at a quarter of the cone angle and a ring of 8 at its edge."""
    half = math.radians(cone_deg) / 2
    dirs = [(1.0, 0.0, 0.0)]
    for angle, count, phase in ((half / 2, 4, math.pi / 4), (half, 8, 0.0)):
        for k in range(count):
            phi = phase + 2 * math.pi * k / count
            dirs.append((math.cos(angle), math.sin(angle) * math.cos(phi), math.sin(angle) * math.sin(phi)))
    return np.array(dirs, dtype=np.float64)


def _yaw_from_quat(w: float, x: float, y: float, z: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ---------------------------------------------------------------------------------------
# records


@dataclass(frozen=True, slots=True)
class Collision:
    """The onset of a contact between the robot and ``other`` ("wall" or an obstacle's name),
    at sim time ``t`` with the robot's axle midpoint at (x, y).

    ``speed_m_s`` is the robot's forward speed at that moment: near zero when a moving
    obstacle walked into a robot that was standing still.
    """

    t: float
    x: float
    y: float
    other: str
    speed_m_s: float = 0.0


@dataclass(frozen=True, slots=True)
class ObstacleState:
    """Where an obstacle is: ``dims`` are (sx, sy, sz) for a box, (radius, height) for a cylinder."""

    name: str
    cls: str
    x: float
    y: float
    yaw: float
    shape: str
    dims: tuple[float, ...]
    moving: bool


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at sim time ``t``: the robot's pose (yaw in radians), its room, the obstacles."""

    t: float
    x: float
    y: float
    yaw: float
    room: str | None
    obstacles: tuple[ObstacleState, ...]


# ---------------------------------------------------------------------------------------
# the world


def _render_backend() -> str:
    """``MUJOCO_GL`` if set, else the backend probed once per process (probing EGL again
    would terminate the display ``mujoco.egl`` holds)."""
    return os.environ.get("MUJOCO_GL", "").strip().lower() or _backend_for_this_process()


def _cannot_render(backend: str, exc: BaseException) -> RenderError:
    packages = _GL_PACKAGES.get(backend, f"{_GL_PACKAGES['egl']} (EGL) or {_GL_PACKAGES['osmesa']} (osmesa)")
    return RenderError(
        f"MuJoCo cannot render offscreen with MUJOCO_GL={backend!r} ({type(exc).__name__}: {exc}); "
        f"install `apt install {packages}`, or set MUJOCO_GL to 'egl' or 'osmesa', "
        "or build the world with render=False"
    )


def open_gl_surface(width: int, height: int) -> GLSurface:
    """A :class:`GLSurface` on the backend of this process, to hand to several
    :func:`open_offscreen` calls in turn; :class:`RenderError` says what to install."""
    mj = _import_mujoco(render=True)
    backend = _render_backend()
    try:
        return GLSurface(width, height, backend)
    except (ImportError, RuntimeError, OSError, AttributeError, mj.FatalError) as exc:
        raise _cannot_render(backend, exc) from exc


def open_offscreen(mj: Any, model: Any, width: int, height: int, surface: GLSurface | None = None) -> Offscreen:
    """An :class:`Offscreen` renderer for ``model`` in ``surface``, or in a GL context of its
    own on the backend of this process (``MUJOCO_GL`` if set, else the probed one);
    :class:`RenderError` says what to install when it cannot be made."""
    backend = surface.backend if surface is not None else _render_backend()
    try:
        return Offscreen(mj, model, width, height, backend, surface)
    except (ImportError, RuntimeError, OSError, AttributeError, mj.FatalError) as exc:
        raise _cannot_render(backend, exc) from exc


class SimWorld:
    """A MuJoCo world with the robot in it. Not thread-safe: use it from the loop's thread.

    ``seed`` drives the wheel speed ripple (``wheel_noise``, relative one-sigma; 0 turns it
    off), so runs repeat exactly for one seed. ``render=False`` skips OpenGL entirely (no
    :meth:`render_rgb` / :meth:`render_labels`). ``loop_offset_s`` maps the fakes' loop
    clock to sim time (see :meth:`sim_time_at`).
    """

    def __init__(
        self,
        spec: WorldSpec,
        body: RobotBody | None = None,
        *,
        seed: int = 0,
        render: bool = True,
        wheel_noise: float = WHEEL_NOISE_SIGMA,
        loop_offset_s: float | None = 0.0,
    ) -> None:
        # everything close() touches exists before anything can raise
        self._renderer: Any = None
        self._model: Any = None
        self._data: Any = None
        self._closed = False
        if not isinstance(spec, WorldSpec):
            raise DriverConfigError("spec", spec, "a WorldSpec (see drivers.sim.world.load_world)")
        body = RobotBody() if body is None else body
        if not isinstance(body, RobotBody):
            raise DriverConfigError("body", body, "a RobotBody")
        if not (isinstance(wheel_noise, int | float) and math.isfinite(wheel_noise) and 0 <= wheel_noise <= 0.2):
            raise DriverConfigError("wheel_noise", wheel_noise, "a number in [0, 0.2]")
        if loop_offset_s is not None and not (isinstance(loop_offset_s, int | float) and math.isfinite(loop_offset_s)):
            raise DriverConfigError("loop_offset_s", loop_offset_s, "None or a finite number of seconds")
        self.spec = spec
        self.body = body
        self.seed = seed
        self.render_enabled = render
        self.collisions: list[Collision] = []
        opened = False
        try:
            self._mj = _import_mujoco(render)
            self._build(wheel_noise, loop_offset_s)
            if render:
                self._open_renderer()
            opened = True
        finally:
            if not opened:
                self.close()

    # -- construction ---------------------------------------------------------------------

    def _build(self, wheel_noise: float, loop_offset_s: float | None) -> None:
        mj = self._mj
        self.mjcf: MjcfWorld = build_mjcf(self.spec, self.body)
        self._model = mj.MjModel.from_xml_string(self.mjcf.xml)
        self._data = mj.MjData(self._model)
        m, d = self._model, self._data
        self._dt = float(m.opt.timestep)

        def geom_id(name: str) -> int:
            return int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, name))

        self._chassis_body = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, ROBOT_BODY))
        self._camera_id = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_CAMERA, CAMERA))
        self._sonar_site = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_SITE, SONAR_SITE))
        self._left = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, LEFT_MOTOR))
        self._right = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, RIGHT_MOTOR))

        ngeom = m.ngeom
        self._label_lut = np.zeros(ngeom + 1, dtype=np.uint8)  # index objid + 1; -1 is background
        for name, label in self.mjcf.geom_labels.items():
            self._label_lut[geom_id(name) + 1] = label
        self._is_robot = [False] * ngeom
        self._robot_geoms = [geom_id(n) for n in self.mjcf.robot_geoms]
        for g in self._robot_geoms:
            self._is_robot[g] = True
        # what a contact with each geom is (None: nothing that counts, e.g. the floor)
        self._object_of: list[str | None] = [None] * ngeom
        for name, obj in self.mjcf.geom_objects.items():
            self._object_of[geom_id(name)] = obj
        # solid walls and obstacles, for the clearance
        self._solid = np.array(
            [g for g in range(ngeom) if self._object_of[g] is not None and m.geom_contype[g] != 0], dtype=np.int64)
        self._solid_aabb_centre = m.geom_aabb[self._solid, :3].copy()
        self._solid_aabb_half = m.geom_aabb[self._solid, 3:].copy()
        self._robot_rbound = m.geom_rbound[self._robot_geoms].copy()

        self._movers: list[tuple[int, Obstacle]] = []
        for body_name, obstacle in zip(self.mjcf.mover_bodies, self.spec.moving_obstacles, strict=True):
            body_id = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, body_name))
            self._movers.append((int(m.body_mocapid[body_id]), obstacle))
        #: how long each walker has held still to let the robot by (its schedule runs late)
        self._mover_delay_s = [0.0] * len(self._movers)
        #: how long each walker has held still without a break; once that is its
        #: ``patience_s`` it walks round the robot until it has caught up with its schedule
        self._mover_held_s = [0.0] * len(self._movers)
        #: the way round (+1 counter-clockwise, -1 clockwise, 0 not blocked) of each walker
        self._mover_turn = [0.0] * len(self._movers)
        #: obstacles held in place by :meth:`pin_obstacle`
        self._pinned: dict[str, tuple[float, float]] = {}

        self._ray_local = sonar_ray_directions(self.body.sonar_cone_deg)
        n = len(self._ray_local)
        self._ray_geomid = np.zeros(n, dtype=np.int32)
        self._ray_dist = np.zeros(n, dtype=np.float64)
        self._ray_normal = np.zeros(3 * n, dtype=np.float64)
        self._cos_max_incidence = math.cos(math.radians(SONAR_MAX_INCIDENCE_DEG))
        self._sonar_groups = np.zeros(6, dtype=np.uint8)
        self._sonar_groups[[GROUP_WORLD, GROUP_FLOOR]] = 1
        self._solid_groups = np.zeros(6, dtype=np.uint8)
        self._solid_groups[GROUP_WORLD] = 1

        self._light_diffuse = m.light_diffuse.copy()
        self._light_specular = m.light_specular.copy()
        self._head_ambient = np.array(m.vis.headlight.ambient, dtype=np.float64)
        self._head_diffuse = np.array(m.vis.headlight.diffuse, dtype=np.float64)
        self._light_level = math.nan

        self._wheel_noise = float(wheel_noise)
        self._rng = np.random.default_rng(self.seed)
        self._ripple = np.zeros(2)
        self._steps_per_ripple = max(1, round(WHEEL_NOISE_PERIOD_S / self._dt))
        self._steps_per_clearance = max(1, round(CLEARANCE_SAMPLE_PERIOD_S / self._dt))
        self._step_count = 0
        self._duty = (0.0, 0.0)
        self._target_m_s = (0.0, 0.0)
        self._touch_t: dict[str, float] = {}
        self._distance_m = 0.0
        self._loop_offset_s = None if loop_offset_s is None else float(loop_offset_s)
        self._clock_checked = False

        self._mj.mj_forward(m, d)
        self._prev_xy = (float(d.qpos[0]), float(d.qpos[1]))
        self._synced = True
        self._set_light(self.spec.light_level(0.0))
        self._min_clearance_m = self._clearance()

    def _open_renderer(self) -> None:
        mj = self._mj
        self._renderer = open_offscreen(mj, self._model, self.body.camera_width_px, self.body.camera_height_px)
        self._scene_option = mj.MjvOption()
        self._scene_option.geomgroup[:] = 0
        self._scene_option.geomgroup[[GROUP_WORLD, GROUP_ROBOT, GROUP_TAPE, GROUP_FLOOR]] = 1
        self._scene_option.sitegroup[:] = 0
        self._camera = mj.MjvCamera()
        self._camera.type = mj.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = self._camera_id

    # -- lifecycle ------------------------------------------------------------------------

    def close(self) -> None:
        """Free the renderer and the model; safe to call twice."""
        self._closed = True
        renderer, self._renderer = self._renderer, None
        self._model = None
        self._data = None
        if renderer is not None:
            renderer.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise DriverClosed("SimWorld is closed")

    # -- time -----------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Sim time, seconds (a whole number of physics steps)."""
        self._check_open()
        return float(self._data.time)

    @property
    def timestep_s(self) -> float:
        return self._dt

    def sim_time_at(self, loop_t: float) -> float:
        """Sim time for the loop-clock time ``loop_t`` (loop time minus ``loop_offset_s``).

        With ``loop_offset_s=0`` (the default, for a virtual loop whose clock starts at 0)
        sim time is loop time. With ``None`` the first call ties the current sim time to
        ``loop_t`` (for a real loop, whose clock reads seconds since boot), and every fake
        sharing this world shares that mapping. A first call that would jump more than
        :data:`MAX_FIRST_JUMP_S` ahead is refused: the offset is wrong for this loop.
        """
        if self._loop_offset_s is None:
            self._loop_offset_s = loop_t - self.t
        sim_t = loop_t - self._loop_offset_s
        if not self._clock_checked:
            self._clock_checked = True
            if sim_t - self.t > MAX_FIRST_JUMP_S:
                raise DriverConfigError(
                    "loop_offset_s", self._loop_offset_s,
                    f"None (tie sim time to the loop clock at the first event) or the loop time of sim "
                    f"time 0: the loop clock reads {loop_t:.3f} s, {sim_t - self.t:.1f} s ahead of sim time")
        return sim_t

    @property
    def loop_offset_s(self) -> float | None:
        """Loop time minus sim time (``None`` until the first event when built with ``None``)."""
        return self._loop_offset_s

    def advance_to(self, t: float) -> None:
        """Step physics from the current sim time to ``t`` (nearest whole step; an earlier
        ``t`` is a no-op), moving the moving obstacles and recording contacts on the way."""
        self._check_open()
        if not (isinstance(t, int | float) and math.isfinite(t)):
            raise DriverConfigError("t", t, "a finite sim time in seconds")
        d = self._data
        steps = int(math.floor((t - d.time) / self._dt + 0.5))
        if steps <= 0:
            return
        for _ in range(steps):
            self._step()
        self._synced = False
        self._set_light(self.spec.light_level(float(d.time)))

    def _step(self) -> None:
        mj, m, d = self._mj, self._model, self._data
        t_next = d.time + self._dt
        for i, (mocap_id, obstacle) in enumerate(self._movers):
            pinned = self._pinned.get(obstacle.name)
            if pinned is not None:
                d.mocap_pos[mocap_id, 0], d.mocap_pos[mocap_id, 1] = pinned
                continue
            x, y = obstacle.position_at(t_next - self._mover_delay_s[i])
            if obstacle.yield_m > 0:
                if 0 < obstacle.patience_s <= self._mover_held_s[i]:  # out of patience
                    x, y, caught_up = self._round_robot(i, x, y)
                    if caught_up:
                        self._mover_held_s[i] = 0.0
                elif self._must_yield(mocap_id, obstacle, x, y):
                    self._mover_delay_s[i] += self._dt
                    self._mover_held_s[i] += self._dt
                    continue
                else:
                    self._mover_held_s[i] = 0.0
            d.mocap_pos[mocap_id, 0] = x
            d.mocap_pos[mocap_id, 1] = y
        self._step_count += 1
        if self._wheel_noise > 0 and self._step_count % self._steps_per_ripple == 0:
            self._update_ripple()
        mj.mj_step(m, d)
        x, y = float(d.qpos[0]), float(d.qpos[1])
        px, py = self._prev_xy
        self._distance_m += math.hypot(x - px, y - py)
        self._prev_xy = (x, y)
        if d.ncon:
            self._record_contacts(float(d.time), x, y)
        if self._step_count % self._steps_per_clearance == 0:
            self._min_clearance_m = min(self._min_clearance_m, self._clearance())

    def _must_yield(self, mocap_id: int, obstacle: Obstacle, x: float, y: float) -> bool:
        """True if moving the walker to (x, y) would bring its edge nearer to the robot's
        footprint than ``yield_m`` *and* nearer than it is now (walking past the robot's front
        at a constant distance is not yielding: the robot has to wait for it)."""
        d = self._data
        new_gap = self._gap_to_robot(x, y) - obstacle.plan_radius_m
        if new_gap >= obstacle.yield_m:
            return False
        now_gap = self._gap_to_robot(float(d.mocap_pos[mocap_id, 0]), float(d.mocap_pos[mocap_id, 1]))
        return new_gap < now_gap - obstacle.plan_radius_m - 1e-9

    def _round_robot(self, i: int, x: float, y: float) -> tuple[float, float, bool]:
        """One step of walker ``i`` walking round the robot towards its schedule's (x, y).

        It moves at most :data:`WALK_ROUND_PACE` times its speed (so it catches up with the
        schedule) and, as far as that allows, never nearer to the robot than ``yield_m``:
        straight for the schedule while that step keeps its distance, otherwise about the
        robot's centre, always the same way round (the way the schedule lay when the robot
        first blocked it), kept ``yield_m`` off the footprint. Returns the new position and
        whether the walker has caught up with its schedule (and so stops walking round)."""
        d = self._data
        mocap_id, obstacle = self._movers[i]
        keep = obstacle.plan_radius_m + obstacle.yield_m
        cx, cy = float(d.mocap_pos[mocap_id, 0]), float(d.mocap_pos[mocap_id, 1])
        reach = WALK_ROUND_PACE * float(obstacle.speed_m_s or 0.0) * self._dt
        dist = math.hypot(x - cx, y - cy)
        f = min(1.0, reach / dist) if dist > 0 else 0.0
        sx, sy = cx + f * (x - cx), cy + f * (y - cy)
        if self._gap_to_robot(sx, sy) >= keep:
            self._mover_turn[i] = 0.0
            return sx, sy, f == 1.0
        rx, ry = self._robot_box()[:2]
        if not self._mover_turn[i]:
            turn = math.remainder(math.atan2(y - ry, x - rx) - math.atan2(cy - ry, cx - rx), math.tau)
            self._mover_turn[i] = math.copysign(1.0, turn)
        a = self._mover_turn[i] * reach / max(math.hypot(cx - rx, cy - ry), 1e-3)
        ca, sa = math.cos(a), math.sin(a)
        nx, ny = self._out_of_robot_way(rx + ca * (cx - rx) - sa * (cy - ry), ry + sa * (cx - rx) + ca * (cy - ry), keep)
        moved = math.hypot(nx - cx, ny - cy)
        if moved > reach:  # no faster than it walks, even when the robot comes at it
            nx, ny = cx + (nx - cx) * reach / moved, cy + (ny - cy) * reach / moved
        return nx, ny, False

    def _robot_box(self) -> tuple[float, float, float, float, float, float]:
        """The robot's footprint: centre (x, y), heading cosine and sine, half length and
        half width (the chassis rectangle, wheels included, 2 cm added to the width)."""
        d = self._data
        w, _qx, _qy, z = (float(v) for v in d.qpos[3:7])
        yaw = 2.0 * math.atan2(z, w)
        return (float(d.qpos[0]), float(d.qpos[1]), math.cos(yaw), math.sin(yaw),
                self.body.chassis_length_m / 2, self.body.chassis_width_m / 2 + 0.02)

    def _out_of_robot_way(self, x: float, y: float, keep_m: float) -> tuple[float, float]:
        """(x, y) if it is at least ``keep_m`` from the robot's footprint, else the nearest
        point that is."""
        rx, ry, c, s, half_l, half_w = self._robot_box()
        along, across = c * (x - rx) + s * (y - ry), -s * (x - rx) + c * (y - ry)
        qa, qc = abs(along) - half_l, abs(across) - half_w
        if math.hypot(max(qa, 0.0), max(qc, 0.0)) >= keep_m:
            return x, y
        sa, sc = math.copysign(1.0, along), math.copysign(1.0, across)
        if qa > 0 and qc > 0:  # off a corner: out along the corner's normal
            r = math.hypot(qa, qc)
            along, across = sa * (half_l + qa * keep_m / r), sc * (half_w + qc * keep_m / r)
        elif qa >= qc:  # in front or behind
            along = sa * (half_l + keep_m)
        else:  # beside
            across = sc * (half_w + keep_m)
        return rx + c * along - s * across, ry + s * along + c * across

    def _gap_to_robot(self, x: float, y: float) -> float:
        """Distance from (x, y) to the robot's footprint (:meth:`_robot_box`)."""
        rx, ry, c, s, half_l, half_w = self._robot_box()
        dx, dy = x - rx, y - ry
        along, across = c * dx + s * dy, -s * dx + c * dy
        return math.hypot(max(abs(along) - half_l, 0.0), max(abs(across) - half_w, 0.0))

    def _record_contacts(self, t: float, x: float, y: float) -> None:
        contact = self._data.contact
        is_robot, object_of = self._is_robot, self._object_of
        for a, b, dist in zip(contact.geom1.tolist(), contact.geom2.tolist(), contact.dist.tolist(), strict=True):
            if is_robot[a]:
                other = object_of[b]
            elif is_robot[b]:
                other = object_of[a]
            else:
                continue
            if other is None:  # the floor, or another robot part
                continue
            last = self._touch_t.get(other)
            if last is None or t - last > COLLISION_GAP_S:
                self.collisions.append(Collision(t=t, x=x, y=y, other=other, speed_m_s=self._forward_speed()))
            self._touch_t[other] = t
            self._min_clearance_m = min(self._min_clearance_m, dist)

    def _update_ripple(self) -> None:
        """One Ornstein-Uhlenbeck step of the per-wheel speed ripple (exact discretisation)."""
        a = math.exp(-WHEEL_NOISE_PERIOD_S / WHEEL_NOISE_TAU_S)
        self._ripple = a * self._ripple + self._wheel_noise * math.sqrt(1 - a * a) * self._rng.standard_normal(2)
        self._apply_ctrl()

    # -- motors ---------------------------------------------------------------------------

    def set_wheel_duty(self, left: float, right: float) -> None:
        """Command normalised wheel duties in [-1, 1] (through the motor model) from now on."""
        self._check_open()
        for name, value in (("left", left), ("right", right)):
            if not (isinstance(value, int | float) and math.isfinite(value) and -1.0 <= value <= 1.0):
                raise DriverConfigError(name, value, "a duty in [-1, 1]")
        body = self.body
        self._duty = (float(left), float(right))
        self._target_m_s = (
            wheel_target_speed_m_s(left, body.max_wheel_speed_m_s, body.motor_dead_band),
            wheel_target_speed_m_s(right, body.max_wheel_speed_m_s, body.motor_dead_band) * (1 + body.motor_asymmetry),
        )
        self._apply_ctrl()

    @property
    def wheel_duty(self) -> tuple[float, float]:
        """The (left, right) duties last applied."""
        return self._duty

    def _apply_ctrl(self) -> None:
        r = self.body.wheel_radius_m
        ctrl = self._data.ctrl
        ctrl[self._left] = self._target_m_s[0] * (1 + self._ripple[0]) / r
        ctrl[self._right] = self._target_m_s[1] * (1 + self._ripple[1]) / r

    # -- state ----------------------------------------------------------------------------

    def _sync(self) -> None:
        """Bring positions (and cameras) up to the current qpos after stepping."""
        if not self._synced:
            mj, m, d = self._mj, self._model, self._data
            mj.mj_kinematics(m, d)
            mj.mj_comPos(m, d)
            mj.mj_camlight(m, d)
            self._synced = True

    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw_rad) of the axle midpoint."""
        self._check_open()
        q = self._data.qpos
        return float(q[0]), float(q[1]), _yaw_from_quat(float(q[3]), float(q[4]), float(q[5]), float(q[6]))

    def _forward_speed(self) -> float:
        d = self._data
        q = d.qpos
        yaw = _yaw_from_quat(float(q[3]), float(q[4]), float(q[5]), float(q[6]))
        return float(d.qvel[0]) * math.cos(yaw) + float(d.qvel[1]) * math.sin(yaw)

    def velocity(self) -> tuple[float, float]:
        """(v_m_s forward along the heading, w_rad_s counter-clockwise)."""
        self._check_open()
        self._sync()
        d = self._data
        v = self._forward_speed()
        rot = d.xmat[self._chassis_body].reshape(3, 3)
        w = float(rot[2] @ d.qvel[3:6])  # free joint angular velocity is in the body frame
        return v, w

    @property
    def distance_m(self) -> float:
        """Path length the chassis has travelled."""
        return self._distance_m

    @property
    def min_clearance_m(self) -> float:
        """Smallest clearance seen so far (sampled every 50 ms, at every contact and at every
        :meth:`clearance_m` call)."""
        return self._min_clearance_m

    @property
    def light_level(self) -> float:
        """The current light level (multiplier of nominal)."""
        return self._light_level

    def _set_light(self, level: float) -> None:
        if level == self._light_level:
            return
        m = self._model
        m.light_diffuse[:] = self._light_diffuse * level
        m.light_specular[:] = self._light_specular * level
        m.vis.headlight.ambient[:] = self._head_ambient * level
        m.vis.headlight.diffuse[:] = self._head_diffuse * level
        self._light_level = level

    # -- sensors --------------------------------------------------------------------------

    def _require_renderer(self) -> Any:
        self._check_open()
        if self._renderer is None:
            raise RenderError("this SimWorld was built with render=False; build it with render=True to render")
        return self._renderer

    def render_rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB from the robot camera at the current sim time."""
        renderer = self._require_renderer()
        self._sync()
        return renderer.render(self._data, self._scene_option, self._camera)

    def render_labels(self) -> np.ndarray:
        """(H, W) uint8 class labels (:data:`LABELS`) from MuJoCo's segmentation rendering."""
        renderer = self._require_renderer()
        self._sync()
        pixels = renderer.render(self._data, self._scene_option, self._camera, segment=True)
        objid, objtype = renderer.segment_geoms(pixels)
        labels = self._label_lut[objid + 1]
        labels[objtype != int(self._mj.mjtObj.mjOBJ_GEOM)] = LABELS["background"]
        return labels

    def _cast(self, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast the sonar cone's rays: (directions (N, 3), distances (N,), normals (N, 3))."""
        self._sync()
        d = self._data
        origin = d.site_xpos[self._sonar_site].copy()
        dirs = self._ray_local @ d.site_xmat[self._sonar_site].reshape(3, 3).T
        n = len(dirs)
        self._mj.mj_multiRay(self._model, d, origin, dirs.ravel(), groups, 1, self._chassis_body,
                             self._ray_geomid, self._ray_dist, self._ray_normal, n, 100.0)
        return dirs, self._ray_dist.copy(), self._ray_normal.reshape(n, 3).copy()

    def sonar_cast(self) -> float | None:
        """HC-SR04 model: the nearest echo over the cone, or ``None`` for no echo.

        A ray's return counts only if its incidence angle is below
        :data:`SONAR_MAX_INCIDENCE_DEG` (grazing echoes are lost, which also hides the floor);
        ``None`` when nothing counted lies within 4 m, or the nearest lies inside 2 cm.
        """
        self._check_open()
        dirs, dist, normal = self._cast(self._sonar_groups)
        cos_incidence = -np.einsum("ij,ij->i", dirs, normal)
        counted = (dist >= 0) & (dist <= SONAR_MAX_RANGE_M) & (cos_incidence >= self._cos_max_incidence)
        if not counted.any():
            return None
        nearest = float(dist[counted].min())
        return None if nearest < SONAR_MIN_RANGE_M else nearest

    def range_ahead_m(self, max_range_m: float = math.inf) -> float:
        """True distance from the sonar over its cone to the nearest wall or obstacle (no
        incidence rule, no noise); ``inf`` if there is none within ``max_range_m``."""
        self._check_open()
        _, dist, _ = self._cast(self._solid_groups)
        hits = dist[(dist >= 0) & (dist <= max_range_m)]
        return float(hits.min()) if hits.size else math.inf

    def _clearance(self) -> float:
        """Smallest signed distance between a robot geom and a wall or obstacle geom.

        Branch and bound: a lower bound for every pair (the robot geom's bounding sphere
        against the other geom's oriented bounding box) orders the pairs, and
        ``mj_geomDistance`` runs only while a pair could still beat the best so far.
        """
        m, d = self._model, self._data
        if self._solid.size == 0:
            return CLEARANCE_MAX_M
        rot = d.geom_xmat[self._solid].reshape(-1, 3, 3)
        centres = d.geom_xpos[self._solid] + np.einsum("nij,nj->ni", rot, self._solid_aabb_centre)
        diff = d.geom_xpos[self._robot_geoms][:, None, :] - centres[None]
        local = np.einsum("nji,knj->kni", rot, diff)
        outside = np.maximum(np.abs(local) - self._solid_aabb_half[None], 0.0)
        lower = (np.sqrt((outside * outside).sum(axis=2)) - self._robot_rbound[:, None]).ravel()
        order = np.argsort(lower)
        n = self._solid.size
        best = CLEARANCE_MAX_M
        geom_distance = self._mj.mj_geomDistance
        for k in order.tolist():
            if lower[k] >= best:
                break
            robot_geom = self._robot_geoms[k // n]
            other = int(self._solid[k % n])
            best = min(best, float(geom_distance(m, d, robot_geom, other, best, None)))
        return best

    def clearance_m(self) -> float:
        """Smallest distance between the robot and any wall or obstacle now (capped at 5 m;
        negative when they interpenetrate)."""
        self._check_open()
        self._sync()
        value = self._clearance()
        self._min_clearance_m = min(self._min_clearance_m, value)
        return value

    # -- ground truth ---------------------------------------------------------------------

    def path_error_m(self) -> float:
        """Distance from the chassis centre to the tape polyline."""
        x, y, _ = self.pose()
        return distance_to_polyline(x, y, self.spec.path.points)

    def truth(self) -> Truth:
        """Ground truth now: robot pose and room, and where every obstacle is."""
        x, y, yaw = self.pose()
        t = self.t
        states = []
        where = {obstacle.name: (float(self._data.mocap_pos[i, 0]), float(self._data.mocap_pos[i, 1]))
                 for i, obstacle in self._movers}
        for ob in self.spec.obstacles:
            ox, oy = where.get(ob.name, ob.at)
            states.append(ObstacleState(
                name=ob.name, cls=ob.cls, x=ox, y=oy, yaw=math.radians(ob.yaw_deg),
                shape=ob.shape, dims=ob.dims, moving=ob.moving))
        return Truth(t=t, x=x, y=y, yaw=yaw, room=self.spec.room_at(x, y), obstacles=tuple(states))

    # -- test hooks -----------------------------------------------------------------------

    def place_robot(self, x: float, y: float, yaw_rad: float) -> None:
        """Put the robot at rest at (x, y, yaw_rad) (for tests and scenario set-up; the
        travelled distance is not counted)."""
        self._check_open()
        d = self._data
        d.qpos[0:3] = (x, y, self.body.wheel_radius_m)
        d.qpos[3:7] = (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))
        d.qvel[:] = 0.0
        self._mj.mj_forward(self._model, d)
        self._prev_xy = (x, y)
        self._synced = True

    def pin_obstacle(self, name: str, x: float | None, y: float | None = None) -> None:
        """Hold the moving obstacle ``name`` at (x, y) from now on, whatever its schedule
        (scenario set-up: "an obstacle appears in front of the robot"); ``x=None`` releases it."""
        self._check_open()
        names = [obstacle.name for _mocap, obstacle in self._movers]
        if name not in names:
            raise DriverConfigError("name", name, f"one of the moving obstacles {sorted(names)}")
        if x is None:
            self._pinned.pop(name, None)
            return
        if y is None or not (math.isfinite(x) and math.isfinite(y)):
            raise DriverConfigError("(x, y)", (x, y), "finite coordinates in metres")
        self._pinned[name] = (float(x), float(y))
        mocap_id = self._movers[names.index(name)][0]
        self._data.mocap_pos[mocap_id, 0:2] = (x, y)
        self._mj.mj_forward(self._model, self._data)

    @property
    def model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model (read it; changing it changes the world)."""
        self._check_open()
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        self._check_open()
        return self._data
