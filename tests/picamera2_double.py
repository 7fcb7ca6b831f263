"""A test double for the parts of picamera2's API that ``drivers.camera`` uses.

It mirrors the source of raspberrypi/picamera2 0.3.x (``picamera2/picamera2.py`` at commit
ec9ab36d, the version with ``sensor=`` configurations, ``ScalerCrops`` and the
``DmaAllocator``; ``picamera2/job.py``; ``picamera2/request.py``), for these behaviours:

- ``Picamera2(camera_num=0)``; ``sensor_modes`` entries with ``format``, ``unpacked``,
  ``bit_depth``, ``size``, ``fps``, ``crop_limits``, ``exposure_limits``;
  ``camera_properties`` with ``PixelArraySize`` and ``PixelArrayActiveAreas``. The defaults
  are a Camera Module V2 (IMX219) on a Pi 4, as picamera2 prints them there.
- ``create_video_configuration(main, lores, raw, transform, colour_space, buffer_count,
  controls, display, encode, queue, sensor, use_case)`` returns a plain dict; unknown stream
  keys raise ``ValueError`` and a lores stream of another format or larger than main,
  unknown ``sensor`` keys, or odd sizes raise ``RuntimeError`` in ``configure``, as
  picamera2's ``check_camera_config`` does on a Pi 4.
- ``configure`` picks the raw mode nearest the ``sensor`` request (output size first, aspect
  ratio, then bit depth, the way libcamera scores modes) and fills in ``stride`` and
  ``sensor`` like ``_update_camera_config``; ``camera_configuration()`` returns it.
- ``start()`` runs the camera: a separate thread plays libcamera and picamera2's NullPreview
  event loop together, completing one frame per ``FrameDurationLimits`` period into a fixed
  pool of ``buffer_count`` buffers (a frame with no free buffer is lost, as on the sensor).
  With ``queue=True`` it keeps only the newest completed request, releasing older ones.
- Jobs work as in picamera2: ``capture_request(wait=None, signal_function=None, flush=None)``
  queues a job (``wait=None`` with a signal function means "don't wait"); jobs run in order
  on the camera thread when a frame arrives (or at once when a completed request is already
  queued), and ``signal_function(job)`` is called *on the camera thread*;
  ``wait(job, timeout=None)`` returns the job's result or raises what it raised;
  ``cancel_all_and_flush()`` cancels the queued jobs.
- ``CompletedRequest``: ``make_array(name)`` returns a copy shaped like picamera2's
  (YUV420 as (H * 3 / 2, stride)), ``get_metadata()`` a dict with ``SensorTimestamp`` (ns
  on ``time.monotonic_ns()``, as on a Pi) and the usual fields, ``release()`` counts down a
  reference count and raises ``RuntimeError`` below zero.
- ``stop()`` runs the stop as a job behind the queued ones (so a pending capture job that no
  frame completes holds it up) and ``close()`` stops and ends the camera thread; both are
  safe to repeat.

Deliberate differences, for tests: ``stop()`` gives up after :data:`STOP_TIMEOUT_S` with
``TimeoutError`` where picamera2 would wait for ever; one thread plays both of picamera2's
threads; and every call is recorded with the thread it came from. Fault injection:
:meth:`Picamera2.stall`, :meth:`Picamera2.skip_frames`, :meth:`Picamera2.fail_make_array`.
"""

from __future__ import annotations

import threading
import time
import types
from concurrent.futures import CancelledError, Future

import numpy as np

#: how long the double's ``stop()`` waits for its stop job before raising TimeoutError, s
STOP_TIMEOUT_S = 2.0
#: the byte that fills a stream's padding columns (must never show in a frame)
PADDING_BYTE = 0xEE

#: IMX219 (Camera Module V2) raw modes on a Pi 4, as ``Picamera2().sensor_modes`` lists them
IMX219_SENSOR_MODES: tuple[dict, ...] = tuple(
    {
        "format": f"SRGGB{bits}{'_CSI2P' if bits == 10 else ''}",
        "unpacked": f"SRGGB{bits}",
        "bit_depth": bits,
        "size": size,
        "fps": fps,
        "crop_limits": crop,
        "exposure_limits": (75, 11766829, None),
    }
    for bits in (10, 8)
    for size, fps, crop in (
        ((640, 480), 206.65, (1000, 752, 1280, 960)),
        ((1640, 1232), 41.85, (0, 0, 3280, 2464)),
        ((1920, 1080), 47.57, (680, 692, 1920, 1080)),
        ((3280, 2464), 21.19, (0, 0, 3280, 2464)),
    )
)

#: IMX219 ``camera_properties``: the native size is larger than the active area
IMX219_CAMERA_PROPERTIES: dict = {
    "Model": "imx219",
    "UnitCellSize": (1120, 1120),
    "Location": 2,
    "Rotation": 180,
    "PixelArraySize": (3296, 2480),
    "PixelArrayActiveAreas": [(8, 8, 3280, 2464)],
    "ColorFilterArrangement": 0,
    "ScalerCropMaximum": (0, 0, 0, 0),
}


def lores_luma(index: int, size: tuple[int, int]) -> np.ndarray:
    """The Y plane the double's camera produces for frame ``index`` of a stream of ``size``."""
    width, height = size
    x = np.arange(width, dtype=np.int64)[None, :]
    y = np.arange(height, dtype=np.int64)[:, None]
    return ((x + 2 * y + 7 * index) % 256).astype(np.uint8)


def lores_yuv420(index: int, size: tuple[int, int], stride: int | None = None) -> np.ndarray:
    """An I420 image laid out as picamera2 returns it: (H * 3 / 2, stride), padding filled."""
    width, height = size
    stride = width if stride is None else stride
    buffer = np.full(stride * height * 3 // 2, PADDING_BYTE, dtype=np.uint8)
    y_plane = buffer[: stride * height].reshape(height, stride)
    y_plane[:, :width] = lores_luma(index, size)
    chroma_len = (stride // 2) * (height // 2)
    for plane, value in ((0, 96 + index % 32), (1, 160 - index % 32)):
        start = stride * height + plane * chroma_len
        buffer[start : start + chroma_len].reshape(height // 2, stride // 2)[:, : width // 2] = value
    return buffer.reshape(height * 3 // 2, stride)


class Job:
    """picamera2's ``Job``: a list of functions run in turn on the camera thread.

    Each function returns ``(done, result)``; the job finishes when the last one is done and
    its result becomes the job's; an exception ends the job and is raised by ``get_result``.
    """

    def __init__(self, functions, signal_function=None):
        self._functions = list(functions)
        self._future: Future = Future()
        self._future.set_running_or_notify_cancel()
        self._signal_function = signal_function
        self._result = None
        self.calls = 0

    def execute(self) -> bool:
        assert self._functions, "Job already completed!"
        try:
            while self._functions:
                done, result = self._functions[0]()
                self.calls += 1
                if not done:
                    break
                self._functions.pop(0)
            if not self._functions:
                self._result = result
        except Exception as exc:  # noqa: BLE001 - picamera2 hands any job error to the waiter
            self._future.set_exception(exc)
            self._functions = []
        return not self._functions

    def signal(self) -> None:
        assert not self._functions, "Job not finished!"
        if not self._future.done():
            self._future.set_result(self._result)
        if self._signal_function:
            self._signal_function(self)

    def get_result(self, timeout=None):
        return self._future.result(timeout=timeout)

    def cancel(self) -> None:
        self._future.set_exception(CancelledError())


class CompletedRequest:
    """picamera2's ``CompletedRequest`` for one frame of the double's camera."""

    def __init__(self, picam2: Picamera2, index: int, timestamp_ns: int) -> None:
        self.picam2 = picam2
        #: frame number on the sensor (libcamera's buffer sequence; not in the metadata)
        self.index = index
        self.timestamp_ns = timestamp_ns
        self.ref_count = 1
        self.config = dict(picam2.camera_config)
        #: (method name, thread ident) of every call made on this request
        self.calls: list[tuple[str, int]] = []
        self.release_count = 0
        self._lock = picam2.request_lock

    def _record(self, name: str) -> None:
        with self._lock:
            self.calls.append((name, threading.get_ident()))

    def _check_alive(self, name: str) -> None:
        if self.ref_count <= 0:
            raise RuntimeError(f"CompletedRequest.{name}() after the request was released")

    def acquire(self) -> None:
        with self._lock:
            if self.ref_count == 0:
                raise RuntimeError("CompletedRequest: acquiring lock with ref_count 0")
            self.ref_count += 1

    def release(self) -> None:
        self._record("release")
        with self._lock:
            self.ref_count -= 1
            self.release_count += 1
            if self.ref_count < 0:
                raise RuntimeError("CompletedRequest: lock now has negative ref_count")
            if self.ref_count == 0:
                self.picam2._buffer_returned()

    def make_array(self, name: str) -> np.ndarray:
        self._record("make_array")
        self._check_alive("make_array")
        stream = self.config.get(name)
        if stream is None:
            raise RuntimeError(f"Stream {name!r} is not defined")
        error = self.picam2._take_make_array_error()
        if error is not None:
            raise error
        if stream["format"] not in ("YUV420", "YVU420"):
            raise RuntimeError("the double only renders YUV420 streams; got " + stream["format"])
        return lores_yuv420(self.index, stream["size"], stream["stride"])

    def get_metadata(self) -> dict:
        self._record("get_metadata")
        self._check_alive("get_metadata")
        crop = self.picam2.configured_mode["crop_limits"]
        return {
            "SensorTimestamp": self.timestamp_ns,
            "ExposureTime": 20000,
            "FrameDuration": self.picam2.frame_duration_us,
            "AnalogueGain": 2.0,
            "DigitalGain": 1.0,
            "ColourGains": (1.8, 1.6),
            "ColourTemperature": 4500,
            "Lux": 350.0,
            "SensorBlackLevels": (4096, 4096, 4096, 4096),
            "ScalerCrop": crop,
            "ScalerCrops": [crop, crop],
            "FocusFoM": 700,
        }


class Picamera2:
    """The parts of ``picamera2.Picamera2`` the camera driver uses (see the module docstring)."""

    def __init__(
        self,
        camera_num: int = 0,
        *,
        sensor_modes: tuple[dict, ...] | list[dict] = IMX219_SENSOR_MODES,
        camera_properties: dict | None = None,
        lores_stride_pad: int = 0,
    ) -> None:
        self.camera_idx = camera_num
        self._sensor_modes = [dict(mode) for mode in sensor_modes]
        self.camera_properties_ = dict(IMX219_CAMERA_PROPERTIES if camera_properties is None else camera_properties)
        #: extra bytes per row of the lores stream, to exercise stride padding
        self.lores_stride_pad = lores_stride_pad
        self.is_open = True
        self.started = False
        self.camera_config: dict | None = None
        self.configured_mode: dict | None = None
        self.frame_duration_us = 33333
        self.lock = threading.Lock()  # protects _job_list and completed_requests, as in picamera2
        self.request_lock = threading.Lock()
        self._job_list: list[Job] = []
        self.completed_requests: list[CompletedRequest] = []
        self._max_queue_len = 1
        self._wake = threading.Condition()
        self._prodded = False
        self._abort = False
        self._thread: threading.Thread | None = None
        self._buffers_in_use = 0
        self._sensor_index = 0
        self._next_frame_ns = 0
        self._stalled = False
        self._skip_frames = 0
        self._make_array_errors: list[BaseException] = []
        # records for the tests
        self.configured: list[dict] = []
        self.handed_out: list[CompletedRequest] = []
        self.capture_request_calls = 0
        self.signal_threads: set[int] = set()
        self.cancelled_jobs = 0
        self.frames_lost_no_buffer = 0
        self.frames_skipped = 0
        self.stop_calls = 0
        self.close_calls = 0
        self.camera_thread_ident: int | None = None

    # -- what the camera offers -------------------------------------------------------------

    @property
    def sensor_modes(self) -> list[dict]:
        return self._sensor_modes

    @property
    def camera_properties(self) -> dict:
        return {} if not self.is_open else self.camera_properties_

    # -- configuration ----------------------------------------------------------------------

    @staticmethod
    def _stream(defaults: dict, updates: dict | None) -> dict | None:
        if updates is None:
            return None
        valid = ("format", "size", "stride", "preserve_ar")
        stream = dict(defaults)
        for key, value in updates.items():
            if key not in valid:
                raise ValueError(f"Bad key {key!r}: valid stream configuration keys are {valid}")
            stream[key] = value
        return stream

    def create_video_configuration(
        self,
        main=None,
        lores=None,
        raw=None,
        transform=None,
        colour_space=None,
        buffer_count=6,
        controls=None,
        display="main",
        encode="main",
        queue=True,
        sensor=None,
        use_case="video",
    ) -> dict:
        """picamera2's defaults are ``main={}``, ``raw={}``, ``controls={}``, ``sensor={}``."""
        if not self.is_open:
            raise RuntimeError("Camera not opened")
        main = self._stream({"format": "XBGR8888", "size": (1280, 720), "preserve_ar": True}, main or {})
        lores = self._stream({"format": "YUV420", "size": main["size"], "preserve_ar": False}, lores)
        raw = self._stream({"format": "SRGGB10_CSI2P", "size": main["size"]}, raw)
        controls = {"NoiseReductionMode": 1, "FrameDurationLimits": (33333, 33333)} | dict(controls or {})
        config = {
            "use_case": use_case,
            "transform": transform,
            "colour_space": colour_space,
            "buffer_count": buffer_count,
            "queue": queue,
            "main": main,
            "lores": lores,
            "raw": raw,
            "controls": controls,
            "sensor": {} if sensor is None else dict(sensor),
        }
        for name in (display, encode):
            if name is not None and config.get(name) is None:
                raise RuntimeError(f"Display stream {name} was not defined")
        config["display"] = display
        config["encode"] = encode
        return config

    @staticmethod
    def _check_stream(stream: dict, name: str) -> None:
        if not isinstance(stream, dict) or "format" not in stream or "size" not in stream:
            raise RuntimeError(f"{name} stream should be a dictionary with format and size")
        size = stream["size"]
        if type(size) is not tuple or len(size) != 2:
            raise RuntimeError("size in " + name + " stream should be (width, height)")
        if size[0] % 2 or size[1] % 2:
            raise RuntimeError("width and height should be even")

    def _choose_mode(self, output_size: tuple[int, int], bit_depth: int) -> dict:
        """The raw mode nearest the request: size error, then aspect ratio, then bit depth."""
        aspect = output_size[0] / output_size[1]

        def score(mode: dict) -> float:
            width, height = mode["size"]
            # a mode smaller than asked costs more than a larger one, as in libcamera
            size_cost = sum(
                2 * (want - got) if want > got else (got - want) / 4
                for want, got in ((output_size[0], width), (output_size[1], height))
            )
            return size_cost + 3000 * abs(aspect - width / height) + 500 * abs(bit_depth - mode["bit_depth"])

        return min(self._sensor_modes, key=score)

    def configure(self, camera_config=None) -> None:
        if self.started:
            raise RuntimeError("Camera must be stopped before configuring")
        if not isinstance(camera_config, dict):
            raise RuntimeError("the double only takes configuration dicts")
        config = {key: (dict(value) if isinstance(value, dict) else value) for key, value in camera_config.items()}
        for name in ("colour_space", "transform", "main", "lores", "raw"):
            if name not in config:
                raise RuntimeError(f"{name!r} key expected in camera configuration")
        sensor = config.get("sensor") or {}
        bad_keys = set(sensor) - {"bit_depth", "output_size"}
        if bad_keys:
            raise RuntimeError(f"Unexpected keys {bad_keys} in sensor configuration")
        self._check_stream(config["main"], "main")
        if config["lores"] is not None:
            self._check_stream(config["lores"], "lores")
            if any(lo > hi for lo, hi in zip(config["lores"]["size"], config["main"]["size"], strict=True)):
                raise RuntimeError("lores stream dimensions may not exceed main stream")
            if config["lores"]["format"] not in ("YUV420", "YVU420"):
                raise RuntimeError("lores stream must be YUV")
        output_size = tuple(sensor.get("output_size") or config["main"]["size"])
        mode = self._choose_mode(output_size, sensor.get("bit_depth") or 10)
        for name, pad in (("main", 0), ("lores", self.lores_stride_pad)):
            if config[name] is not None:
                width, height = config[name]["size"]
                config[name]["stride"] = width + pad
                config[name]["framesize"] = (width + pad) * height * 3 // 2
        config["sensor"] = {"bit_depth": mode["bit_depth"], "output_size": tuple(mode["size"])}
        shortest_us = round(1e6 / mode["fps"])
        self.frame_duration_us = max(shortest_us, int(config["controls"]["FrameDurationLimits"][0]))
        self._max_queue_len = 1 if config["queue"] and config["buffer_count"] > 1 else 0
        self.configured.append(camera_config)
        self.configured_mode = mode
        self.camera_config = config

    def camera_configuration(self) -> dict:
        return self.camera_config

    # -- running ----------------------------------------------------------------------------

    def start(self, config=None, show_preview=False) -> None:
        if config is not None:
            self.configure(config)
        if self.camera_config is None:
            raise RuntimeError("Camera has not been configured")
        if self.started:
            return
        if self._thread is None:
            self._abort = False
            self._thread = threading.Thread(target=self._run, name="picamera2-double", daemon=True)
            self._thread.start()
        with self._wake:
            self._next_frame_ns = time.monotonic_ns() + self.frame_duration_us * 1000
            self.started = True
            self._wake.notify_all()

    def _run(self) -> None:
        """The camera thread: a frame every period, then picamera2's ``process_requests``."""
        self.camera_thread_ident = threading.get_ident()
        while True:
            with self._wake:
                while True:
                    if self._abort:
                        return
                    if self._prodded:
                        self._prodded = False
                        new_request = None
                        break
                    now_ns = time.monotonic_ns()
                    if self.started and now_ns >= self._next_frame_ns:
                        new_request = self._expose()
                        break
                    timeout_s = (self._next_frame_ns - now_ns) / 1e9 if self.started else None
                    self._wake.wait(timeout_s)
            self._process_requests(new_request)

    def _expose(self) -> CompletedRequest | None:
        """One sensor frame at the scheduled time; None when it is lost. Called with ``_wake`` held."""
        timestamp_ns = self._next_frame_ns
        self._next_frame_ns += self.frame_duration_us * 1000
        index = self._sensor_index
        self._sensor_index += 1
        if self._stalled:
            return None
        if self._skip_frames:
            self._skip_frames -= 1
            self.frames_skipped += 1
            return None
        with self.request_lock:
            if self._buffers_in_use >= self.camera_config["buffer_count"]:
                self.frames_lost_no_buffer += 1
                return None
            self._buffers_in_use += 1
        return CompletedRequest(self, index, timestamp_ns)

    def _buffer_returned(self) -> None:
        """Called with ``request_lock`` held when a request's last reference is released."""
        self._buffers_in_use -= 1

    def _process_requests(self, new_request: CompletedRequest | None) -> None:
        finished_jobs = []
        with self.lock:
            if new_request is not None:
                self.completed_requests.append(new_request)
            while self._job_list:
                if self._job_list[0].execute():
                    finished_jobs.append(self._job_list.pop(0))
                else:
                    break
            while len(self.completed_requests) > self._max_queue_len:
                self.completed_requests.pop(0).release()
        for job in finished_jobs:
            job.signal()

    def _prod(self) -> None:
        with self._wake:
            self._prodded = True
            self._wake.notify_all()

    def dispatch_functions(self, functions, wait, signal_function=None, immediate=False):
        if wait is None:
            wait = signal_function is None
        timeout = None if wait is True else wait
        with self.lock:
            only_job = not self._job_list
            job = Job(functions, self._recording(signal_function))
            self._job_list.append(job)
            if only_job and (self.completed_requests or immediate):
                self._prod()
        return job.get_result(timeout=timeout) if wait else job

    def _recording(self, signal_function):
        if signal_function is None:
            return None

        def signal(job):
            self.signal_threads.add(threading.get_ident())
            signal_function(job)

        return signal

    def _capture_request_(self):
        if not self.completed_requests:
            return (False, None)
        request = self.completed_requests.pop(0)
        self.handed_out.append(request)
        return (True, request)

    def capture_request(self, wait=None, signal_function=None, flush=None):
        if flush is not None:
            raise NotImplementedError("the double does not implement flush")
        self.capture_request_calls += 1
        return self.dispatch_functions([self._capture_request_], wait, signal_function)

    def wait(self, job, timeout=None):
        return job.get_result(timeout=timeout)

    def cancel_all_and_flush(self) -> None:
        with self.lock:
            for job in self._job_list:
                job.cancel()
                self.cancelled_jobs += 1
            self._job_list = []

    def _stop_(self):
        """Runs as a job on the camera thread, so ``self.lock`` is already held."""
        with self._wake:
            self.started = False
        while self.completed_requests:
            self.completed_requests.pop(0).release()
        return (True, None)

    def stop(self) -> None:
        self.stop_calls += 1
        if not self.started:
            return
        try:
            self.dispatch_functions([self._stop_], wait=STOP_TIMEOUT_S, immediate=True)
        except TimeoutError as exc:
            raise TimeoutError(
                f"the double's stop() waited {STOP_TIMEOUT_S} s behind queued jobs; picamera2 would hang here"
            ) from exc

    def close(self) -> None:
        self.close_calls += 1
        if not self.is_open:
            return
        self.stop()
        with self._wake:
            self._abort = True
            self._wake.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        self._thread = None
        self.is_open = False

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()

    # -- fault injection --------------------------------------------------------------------

    def stall(self) -> None:
        """No more frames complete (a loose ribbon cable)."""
        with self._wake:
            self._stalled = True

    def resume(self) -> None:
        with self._wake:
            self._stalled = False

    def skip_frames(self, count: int) -> None:
        """The next ``count`` sensor frames are lost; their timestamps still pass."""
        with self._wake:
            self._skip_frames += count

    def fail_make_array(self, count: int, error: BaseException | None = None) -> None:
        """The next ``count`` calls of ``make_array`` raise ``error`` (a RuntimeError by default)."""
        with self.request_lock:
            for _ in range(count):
                self._make_array_errors.append(error or RuntimeError("Format YUV420 not supported"))

    def _take_make_array_error(self) -> BaseException | None:
        with self.request_lock:
            return self._make_array_errors.pop(0) if self._make_array_errors else None

    # -- what the tests read ----------------------------------------------------------------

    def unreleased(self) -> list[CompletedRequest]:
        """Requests handed to the application whose reference it still holds."""
        with self.request_lock:
            return [request for request in self.handed_out if request.ref_count > 0]

    def calls_on_requests(self) -> list[tuple[str, int]]:
        with self.request_lock:
            return [call for request in self.handed_out for call in request.calls]


def picamera2_module(*, fail_open: bool = False, **kwargs) -> types.ModuleType:
    """A stand-in for the ``picamera2`` module: ``Picamera2(camera_num)`` builds the double.

    With ``fail_open`` it raises like picamera2 does when no camera is attached. The doubles
    it made are in the module's ``instances`` list.
    """
    module = types.ModuleType("picamera2")
    module.instances = []

    def open_camera(camera_num=0, verbose_console=None, tuning=None, allocator=None):
        if fail_open:
            raise RuntimeError("Camera __init__ sequence did not complete.")
        instance = Picamera2(camera_num, **kwargs)
        module.instances.append(instance)
        return instance

    module.Picamera2 = open_camera
    return module
