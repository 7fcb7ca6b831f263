"""``robot check``: the preflight that says whether the robot can start, one row per concern.

Each check returns a :class:`Row` (name, status, detail). ``ok`` means ready (a fake backend
selected in the config counts as ready: the row says so), ``fail`` names what is wrong and
what to do about it, ``skip`` means the row does not apply to this config (the UART with GPIO
motors) or cannot be judged (everything after an invalid config). The systemd unit runs
``robot check`` as ``ExecStartPre=``, so a failing row keeps the service from starting and
the journal shows the table (``docs/install.md``).

Nothing here moves anything or claims a device another process may hold: the camera is only
listed, the GPIO pins only looked up on the board, the UART opened and closed without a byte
sent.
"""

from __future__ import annotations

import dataclasses
import grp
import os
import shutil
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robot.config import Config, load_config
from robot.errors import ConfigError

OK = "ok"
FAIL = "fail"
SKIP = "skip"

#: ``WatchdogSec=`` of ``systemd/robot.service``; the loop must ping at least twice per period
#: (sd_watchdog_enabled(3): "send WATCHDOG=1 ... at least every half of the time")
SERVICE_WATCHDOG_S = 2.0
#: ``sun_path`` of ``struct sockaddr_un`` on Linux holds 108 bytes with the terminating NUL
SOCKET_PATH_MAX_BYTES = 107
#: the row names, in the order they are checked and printed
ROWS = ("config", "watchdog", "models", "map", "numba cache", "camera", "gpio", "uart", "disk", "socket")

_MIB = 1024 * 1024


@dataclass(frozen=True)
class Row:
    name: str
    status: str
    detail: str

    def as_dict(self) -> dict[str, str]:
        return dataclasses.asdict(self)


def run_checks(
    config_paths: Sequence[str | Path] = (),
    *,
    pin_factory: Any = None,
    camera_info: Callable[[], list[dict[str, Any]]] | None = None,
) -> list[Row]:
    """Every row of the preflight, in :data:`ROWS` order.

    ``config_paths`` are layered like ``robot run --config A --config B``; none means the
    defaults. ``pin_factory`` is a gpiozero pin factory to use instead of gpiozero's default
    (tests pass a ``MockFactory``); ``camera_info`` replaces ``Picamera2.global_camera_info``.
    """
    config_row, cfg = check_config(config_paths)
    rows = [config_row]
    if cfg is None:
        return rows + [Row(name, SKIP, "config invalid") for name in ROWS[1:]]
    rows.append(check_watchdog(cfg))
    rows.append(check_models(model_paths(cfg), appearance=cfg.detect.appearance == "segment"))
    rows.append(check_map(cfg))
    rows.append(check_numba_cache())
    rows.append(check_camera(cfg, camera_info=camera_info))
    rows.append(check_gpio(cfg, pin_factory=pin_factory))
    rows.append(check_uart(cfg))
    rows.append(check_disk(cfg))
    rows.append(check_socket(cfg))
    return rows


def failed(rows: Sequence[Row]) -> list[str]:
    """The names of the rows that failed."""
    return [row.name for row in rows if row.status == FAIL]


def format_table(rows: Sequence[Row]) -> str:
    """The rows as an aligned table, then ``failed: a, b`` or ``all checks passed``."""
    width = max(len(row.name) for row in rows)
    lines = [f"  {'check':<{width}}  status  detail"]
    lines += [f"  {row.name:<{width}}  {row.status:<6}  {row.detail}" for row in rows]
    bad = failed(rows)
    lines.append(f"failed: {', '.join(bad)}" if bad else "all checks passed")
    return "\n".join(lines)


# -- config -------------------------------------------------------------------------------------


def check_config(config_paths: Sequence[str | Path]) -> tuple[Row, Config | None]:
    """The layered config loads and every key is valid."""
    paths = [str(p) for p in config_paths]
    try:
        cfg = load_config(paths or None)
    except ConfigError as exc:
        return Row("config", FAIL, str(exc)), None
    shown = ", ".join(paths) if paths else "defaults (no --config given)"
    drivers = cfg.drivers
    return (
        Row("config", OK, f"{shown}; camera {drivers.camera!r}, sonar {drivers.sonar!r}, motors {drivers.motors!r}"),
        cfg,
    )


def check_watchdog(cfg: Config, watchdog_s: float = SERVICE_WATCHDOG_S) -> Row:
    """The loop's watchdog task pings systemd at least twice per ``WatchdogSec=``."""
    period_s = 1.0 / cfg.loop.watchdog_hz
    limit_s = watchdog_s / 2
    if period_s > limit_s:
        return Row(
            "watchdog", FAIL,
            f"`loop.watchdog_hz` = {cfg.loop.watchdog_hz:g} pings every {period_s:g} s; the unit's "
            f"WatchdogSec={watchdog_s:g}s needs a ping at least every {limit_s:g} s "
            f"(watchdog_hz >= {1 / limit_s:g})",
        )
    return Row("watchdog", OK, f"ping every {period_s:g} s, WatchdogSec={watchdog_s:g}s")


# -- models -------------------------------------------------------------------------------------


def model_paths(cfg: Config) -> list[Path]:
    """Every ONNX file the config names: each string value ending in ``.onnx`` (a relative one
    taken from the ``models`` package folder), and the models the firmware loads by name (the
    U-Net when ``[models] path_follower = "segment"``, the room classifier when ``[models] place =
    "on"``, the detector, classifier and position MLP when ``[models] objects = "on"``)."""
    import models

    base = Path(models.__file__).resolve().parent
    found = []
    for section in dataclasses.fields(cfg):
        table = getattr(cfg, section.name)
        for f in dataclasses.fields(table):
            value = getattr(table, f.name)
            if isinstance(value, str) and value.lower().endswith(".onnx"):
                path = Path(value)
                found.append(path if path.is_absolute() else base / path)
    # the models the firmware loads by name ([models] dir, docs/models.md)
    from robot.inference import model_path

    if cfg.models.path_follower == "segment" or cfg.detect.appearance == "segment":
        found.append(model_path(cfg, "segment"))
    if cfg.models.place == "on":
        found.append(model_path(cfg, "place"))
    if cfg.models.objects == "on":
        found += [model_path(cfg, name) for name in ("detector", "classifier", "position")]
    return found


def check_models(paths: Sequence[Path], *, appearance: bool = False) -> Row:
    """Each model loads as start-up loads it (:class:`robot.inference.OnnxModel`: the file, its
    model card beside it, onnxruntime, and the graph's inputs and outputs against the card's);
    the segmentation model also passes the :class:`robot.perception.segment.Segmenter`'s card
    checks, and with ``appearance`` (``[detect] appearance = "segment"``) has the obstacle class
    the detector takes as its cue."""
    if not paths:
        return Row("models", OK, "no models configured")
    from robot.inference import ModelError, OnnxModel
    from robot.perception.segment import APPEARANCE_CUE, Segmenter

    problems: list[str] = []
    loaded: list[str] = []
    for path in paths:
        try:
            model = OnnxModel(path, threads=1)
            if path.stem == "segment":
                net = Segmenter(model)
                if appearance:
                    net.require_obstacle_class(APPEARANCE_CUE)
        except ModelError as exc:
            problems.append(str(exc))
            continue
        loaded.append(path.name)
    if problems:
        return Row("models", FAIL, "; ".join(problems))
    return Row("models", OK, f"{len(loaded)} loaded with the shapes their cards declare: {', '.join(loaded)}")


# -- Numba's cache ------------------------------------------------------------------------------


def _cached_kernels() -> list[tuple[str, Path, Path, object]]:
    """(name, index file Numba reads, source file, dispatcher) of every kernel compiled with
    ``cache=True``."""
    from numba.core.dispatcher import Dispatcher

    found = []
    abiflags = getattr(sys, "abiflags", "")
    for name, module in sorted(sys.modules.items()):
        if not name.startswith("kernels.") or module is None:
            continue
        for obj in vars(module).values():
            if not isinstance(obj, Dispatcher) or obj.py_func.__module__ != name:
                continue
            cache_path = obj.stats.cache_path
            if cache_path is None:  # cache=False: an inlined helper
                continue
            func = obj.py_func
            # numba.core.caching._CacheImpl: "<module>.<qualname>-<first line>.py<XY><abiflags>.nbi"
            base = f"{name.rsplit('.', 1)[-1]}.{func.__qualname__}".replace("<", "").replace(">", "")
            index = f"{base}-{func.__code__.co_firstlineno}.py{sys.version_info[0]}{sys.version_info[1]}{abiflags}.nbi"
            found.append((f"{name}.{func.__qualname__}", Path(cache_path) / index, Path(func.__code__.co_filename), obj))
    return found


def _is_cached(index: Path, source: Path, dispatcher: object) -> bool:
    """Whether Numba would load this kernel from its cache: its index holds entries for the
    source as it is now (Numba's own test: the index stores the source's mtime and size)."""
    try:
        return bool(dispatcher._cache._cache_file._load_index())  # type: ignore[attr-defined]
    except (AttributeError, OSError, EOFError, ValueError):
        # not Numba's layout (another version): fall back on file times
        return index.is_file() and index.stat().st_mtime >= source.stat().st_mtime


def check_map(cfg: Config) -> Row:
    """The localization's map loads (``[localize] map``, when ``[localize] enabled``)."""
    if not cfg.localize.enabled:
        return Row("map", SKIP, "`[localize] enabled` is false")
    from robot.app import localizer

    try:
        loc = localizer(cfg)
    except ConfigError as exc:
        return Row("map", FAIL, str(exc))
    assert loc is not None
    m = loc.map
    return Row("map", OK, f"{cfg.localize.map} ({m.name}): {len(m.rooms)} rooms, {len(m.segments)} faces, "
                          f"{m.tape_length_m:.1f} m of tape, {loc.n} particles")


def check_numba_cache() -> Row:
    """The cache folder is writable where Numba will put it, and says how many kernels it holds."""
    try:
        import kernels  # noqa: F401 - importing probes the cache (kernels/_cache.py)
        from kernels._cache import check_numba_cache as probe
        from kernels._cache import numba_cache_dir

        probe()  # again: the environment may have changed since kernels was first imported
    except RuntimeError as exc:  # kernels.KernelCacheError, from the import or the probe
        return Row("numba cache", FAIL, str(exc))
    import numba

    if numba.config.DISABLE_JIT:
        return Row("numba cache", OK, "NUMBA_DISABLE_JIT=1: nothing is compiled")
    where, from_env = numba_cache_dir()
    origin = "from NUMBA_CACHE_DIR" if from_env else "beside the source, NUMBA_CACHE_DIR not set"
    entries = _cached_kernels()
    cold = [name for name, index, source, dispatcher in entries if not _is_cached(index, source, dispatcher)]
    if cold:
        state = (
            f"cold: {len(cold)} of {len(entries)} kernels not cached (the next start compiles them, "
            "minutes on a Pi 4; warm it with `python -c 'import kernels; kernels.warm_up()'` as the service user)"
        )
    else:
        state = f"warm: all {len(entries)} kernels cached"
    return Row("numba cache", OK, f"{where} ({origin}) writable; {state}")


# -- devices ------------------------------------------------------------------------------------


def _default_camera_info() -> list[dict[str, Any]]:
    import picamera2  # the hardware library: apt's python3-picamera2

    return list(picamera2.Picamera2.global_camera_info())


def check_camera(cfg: Config, *, camera_info: Callable[[], list[dict[str, Any]]] | None = None) -> Row:
    """picamera2 imports and lists a camera; or the fake or the video file the config selects."""
    kind = cfg.drivers.camera
    if kind == "sim":
        return Row("camera", OK, "fake selected (drivers.camera = 'sim')")
    if kind == "video":
        video = cfg.drivers.video_path
        if not video:
            return Row("camera", FAIL, "`drivers.camera` = 'video' needs `drivers.video_path`; it is empty")
        if not Path(video).exists():
            return Row("camera", FAIL, f"`drivers.video_path` {video!r}: no such file or folder")
        return Row("camera", OK, f"fake selected (video {video})")
    from drivers.camera import _PICAMERA2_INSTALL_HINT

    try:
        cameras = (camera_info or _default_camera_info)()
    except ImportError as exc:
        return Row("camera", FAIL, f"picamera2 is not importable ({exc}); {_PICAMERA2_INSTALL_HINT}")
    except (RuntimeError, OSError) as exc:
        return Row("camera", FAIL, f"picamera2 could not list the cameras: {exc!r}")
    if not cameras:
        return Row(
            "camera", FAIL,
            "picamera2 lists no camera: check the ribbon cable and `rpicam-hello --list-cameras` "
            "(and, under the service, the DeviceAllow= lines of the unit)",
        )
    shown = ", ".join(f"{c.get('Model', '?')} (num {c.get('Num', i)})" for i, c in enumerate(cameras))
    return Row("camera", OK, f"{len(cameras)} camera(s): {shown}")


def _gpio_pins(cfg: Config) -> dict[str, int]:
    d = cfg.drivers
    pins: dict[str, int] = {}
    if d.sonar == "hcsr04":
        pins["drivers.sonar_trigger_pin"] = d.sonar_trigger_pin
        pins["drivers.sonar_echo_pin"] = d.sonar_echo_pin
    if d.motors == "gpio":
        for side in ("left", "right"):
            for i, pin in enumerate(getattr(d, f"{side}_motor_pins")):
                pins[f"drivers.{side}_motor_pins[{i}]"] = pin
    return pins


def check_gpio(cfg: Config, *, pin_factory: Any = None) -> Row:
    """gpiozero's pin factory starts and every configured pin is a GPIO on this board."""
    pins = _gpio_pins(cfg)
    if not pins:
        d = cfg.drivers
        return Row("gpio", OK, f"no GPIO in use (sonar {d.sonar!r}, motors {d.motors!r}; fake or serial selected)")
    from gpiozero import Device
    from gpiozero.exc import GPIOZeroError

    factory = pin_factory
    if factory is None:
        chosen = os.environ.get("GPIOZERO_PIN_FACTORY")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                Device.ensure_pin_factory()
            except (GPIOZeroError, ImportError, OSError, RuntimeError) as exc:
                fallbacks = "; ".join(str(w.message) for w in caught)
                hint = f" ({fallbacks})" if fallbacks else ""
                which = f"GPIOZERO_PIN_FACTORY={chosen!r}" if chosen else "no default pin factory"
                return Row("gpio", FAIL, f"gpiozero could not start a pin factory, {which}: {exc}{hint}; "
                           "on the Pi install python3-lgpio")
        factory = Device.pin_factory
    try:
        board = factory.board_info
        bad = []
        for key, pin in pins.items():
            try:
                board.to_gpio(pin)
            except (GPIOZeroError, ValueError) as exc:
                bad.append(f"`{key}` = {pin}: {exc}")
    except (GPIOZeroError, OSError) as exc:
        return Row("gpio", FAIL, f"{type(factory).__name__}: cannot read the board's pins: {exc}")
    if bad:
        return Row("gpio", FAIL, "; ".join(bad))
    used = ", ".join(str(p) for p in pins.values())
    return Row("gpio", OK, f"{type(factory).__name__} on {board.model}: GPIO {used}")


def check_uart(cfg: Config) -> Row:
    """With a serial motor controller: its port opens (nothing is sent)."""
    d = cfg.drivers
    if d.motors != "serial":
        return Row("uart", SKIP, f"motors are {d.motors!r}, not 'serial'")
    import serial

    try:
        port = serial.serial_for_url(d.serial_url, baudrate=d.serial_baudrate, timeout=0)
    except ValueError as exc:
        return Row("uart", FAIL, f"`drivers.serial_url` {d.serial_url!r} is not a pyserial URL or device: {exc}")
    except (serial.SerialException, OSError) as exc:
        return Row("uart", FAIL, f"`drivers.serial_url` {d.serial_url!r} does not open: {exc}")
    port.close()
    return Row("uart", OK, f"{d.serial_url} opens at {d.serial_baudrate} baud")


# -- folders ------------------------------------------------------------------------------------


def _existing_ancestor(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _dir_usable(path: Path, key: str) -> str | None:
    """``None`` if ``path`` is a writable folder or can be created; else what is wrong."""
    if path.exists():
        if not path.is_dir():
            return f"`{key}` {str(path)!r} is not a folder"
        if not os.access(path, os.W_OK | os.X_OK):
            return f"`{key}` {str(path)!r} is not writable by uid {os.geteuid()}"
        return None
    base = _existing_ancestor(path)
    if not base.is_dir() or not os.access(base, os.W_OK | os.X_OK):
        return f"`{key}` {str(path)!r} does not exist and {str(base)!r} is not writable by uid {os.geteuid()}"
    return None


def check_disk(cfg: Config) -> Row:
    """The runs folder is writable (or can be made) and its disk has ``min_free_mb`` free."""
    s = cfg.service
    runs = Path(s.runs_dir)
    problem = _dir_usable(runs, "service.runs_dir")
    if problem:
        return Row("disk", FAIL, problem)
    free_mb = shutil.disk_usage(_existing_ancestor(runs)).free / _MIB
    if free_mb < s.min_free_mb:
        return Row("disk", FAIL, f"{runs}: {free_mb:.0f} MB free, below `service.min_free_mb` = {s.min_free_mb:g}")
    made = "" if runs.exists() else " (created on first run)"
    return Row("disk", OK, f"{runs}{made}: {free_mb:.0f} MB free (floor {s.min_free_mb:g} MB)")


def check_socket(cfg: Config) -> Row:
    """The control socket and the hardware lock can be created, and the socket's group exists
    and can be given to the socket."""
    s = cfg.service
    problems = []
    if len(os.fsencode(s.socket_path)) > SOCKET_PATH_MAX_BYTES:
        problems.append(f"`service.socket_path` is {len(os.fsencode(s.socket_path))} bytes; "
                        f"a Unix socket path holds at most {SOCKET_PATH_MAX_BYTES}")
    for key, path in (("service.socket_path", s.socket_path), ("service.lock_path", s.lock_path)):
        problem = _dir_usable(Path(path).parent, f"{key}'s folder")
        if problem:
            problems.append(problem)
    try:
        gid = grp.getgrnam(s.socket_group).gr_gid
    except KeyError:
        problems.append(f"`service.socket_group` {s.socket_group!r}: no such group (scripts/install-pi creates 'robot')")
    else:
        if os.geteuid() != 0 and gid != os.getegid() and gid not in os.getgroups():
            problems.append(f"`service.socket_group` {s.socket_group!r}: uid {os.geteuid()} is not in that group, "
                            "so it cannot give it the socket")
    if problems:
        return Row("socket", FAIL, "; ".join(problems))
    return Row("socket", OK, f"{s.socket_path} (group {s.socket_group}), lock {s.lock_path}")
