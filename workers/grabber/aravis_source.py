"""GigE Vision and USB3 Vision cameras through Aravis (PyGObject).

Config table (``[cameras.<name>]``)::

    backend = "aravis"
    device = "192.168.10.21"    # an IP address (opened directly, nothing is broadcast),
                                #   "Fake_1" (Aravis's built-in fake camera), or a device id
                                #   such as "Basler-21734321" (needs discovery = true)
    discovery = false           # allow GigE Vision / USB3 Vision discovery to find `device`
                                #   by id: it broadcasts on every network interface
    pixel_format = "BayerRG8"   # optional: Mono8, Mono16, RGB8, BGR8, BayerRG8/BG8/GB8/GR8
    width = 640                 # optional region of interest (default: the camera's)
    height = 480
    offset_x = 0
    offset_y = 0
    fps = 30.0                  # optional: free-run frame rate
    exposure_us = 8000.0        # optional: exposure time, microseconds
    gain_db = 0.0               # optional: gain, the camera's units (usually dB; alias gain)
    trigger = "free-run"        # "free-run", "software" or "hardware"
    trigger_line = "Line0"      # hardware trigger: the input line (TriggerSource)
    trigger_activation = "RisingEdge"   # optional: hardware trigger edge
    buffers = 8                 # the stream's buffer pool
    control_timeout_s = 10.0    # how long opening waits for the GigE control privilege
                                #   that another controller still holds

Frames: ``seq`` is the camera's frame id (the GigE Vision block id, 16-bit and wrapping on
GigE Vision 1.x, skipping 0) unwrapped to an increasing count and made relative to the first
frame, so that every camera of a triggered rig starts at trigger 0; the raw id is kept as
``frame_id``. ``t_ns`` is the buffer's system timestamp (host ``CLOCK_REALTIME``, ns, the
``time.time_ns()`` clock), or the arrival time where the driver sets none.

GigE Vision gives one application at a time the control privilege. A controller that died
without releasing it (a grabber killed by SIGKILL or a crash) keeps it until the camera's
heartbeat timeout expires (``GevHeartbeatTimeout``, 3 s by default), so a restarted grabber
would find the camera read-only. :meth:`AravisSource.open` therefore asks for the privilege
again until ``control_timeout_s`` has passed, and then fails with RuntimeError (exit 1: the
supervisor or systemd tries again later) naming the camera, not with a configuration error.

A camera whose control channel is lost (unplugged, rebooted) makes :meth:`AravisSource.grab`
raise RuntimeError, so that the worker fails and is restarted.

Statistics: the stream's own counters (``completed``, ``failed``, ``underruns``,
``timeouts``, ``missing_frames``) plus the frames this source saw broken or skipped
(``gaps``: missing frame ids between delivered frames).

PyGObject is imported only when a source is created: without it (or without Aravis's
typelib) :func:`from_spec` raises an InputError saying what to install.
"""

from __future__ import annotations

import ipaddress
import logging
import time
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.errors import InputError
from workers.grabber.sources import GrabbedFrame, spec_field

log = logging.getLogger(__name__)

Image = NDArray[np.uint8]

INSTALL_HELP = ("the aravis back-end needs PyGObject and Aravis's introspection data: "
                "pip install 'hulltrack[aravis]' (PyGObject < 3.51; building it needs "
                "libgirepository1.0-dev libcairo2-dev pkg-config gcc) and "
                "apt-get install gir1.2-aravis-0.8")

#: PFNC pixel format codes (GenICam Pixel Format Naming Convention) -> names.
PIXEL_FORMATS: dict[int, str] = {
    0x01080001: "Mono8",
    0x01100007: "Mono16",
    0x02180014: "RGB8",
    0x02180015: "BGR8",
    0x01080008: "BayerGR8",
    0x01080009: "BayerRG8",
    0x0108000A: "BayerGB8",
    0x0108000B: "BayerBG8",
}

# OpenCV names a Bayer pattern by the second row's second and third pixels, PFNC by the
# first row's first two: PFNC BayerRG (R at (0, 0)) is OpenCV's BayerBG, and so on.
_BAYER_TO_BGR: dict[str, int] = {
    "BayerRG8": cv2.COLOR_BayerBG2BGR,
    "BayerBG8": cv2.COLOR_BayerRG2BGR,
    "BayerGR8": cv2.COLOR_BayerGB2BGR,
    "BayerGB8": cv2.COLOR_BayerGR2BGR,
}

TRIGGERS = ("free-run", "software", "hardware")

#: How long :meth:`AravisSource.open` waits for the GigE control privilege by default:
#: over three heartbeat timeouts of 3 s, the GigE Vision default.
CONTROL_TIMEOUT_S = 10.0
CONTROL_RETRY_S = 0.25

#: GigE Vision 1.x block ids are 16-bit and skip 0: 1 .. 65535, then 1 again.
GEV1_ID_PERIOD = 65535


def to_bgr(data: bytes | NDArray[Any], width: int, height: int, pixel_format: str) -> Image:
    """One camera buffer as an (H, W, 3) uint8 BGR image.

    Parameters
    ----------
    data : bytes or ndarray
        The buffer's image bytes, rows possibly padded at the end (the stride is inferred).
    width, height : int
        Image size in pixels.
    pixel_format : str
        A PFNC name of :data:`PIXEL_FORMATS`. Bayer mosaics are demosaiced (bilinear);
        Mono16 keeps its 8 most significant bits.

    Raises
    ------
    ValueError
        For an unsupported format or a buffer too small for the image.
    """
    bytes_per_pixel = {"Mono8": 1, "Mono16": 2, "RGB8": 3, "BGR8": 3}.get(
        pixel_format, 1 if pixel_format in _BAYER_TO_BGR else 0)
    if bytes_per_pixel == 0:
        raise ValueError(f"unsupported pixel format {pixel_format!r} "
                         f"(supported: {', '.join(PIXEL_FORMATS.values())})")
    raw = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes | bytearray) \
        else np.asarray(data, dtype=np.uint8).reshape(-1)
    row_bytes = width * bytes_per_pixel
    if height <= 0 or width <= 0 or raw.size < row_bytes * height:
        raise ValueError(f"{pixel_format} buffer of {raw.size} bytes is too small for "
                         f"{width}x{height}")
    stride = raw.size // height
    rows = raw[: stride * height].reshape(height, stride)[:, :row_bytes]
    contiguous = np.ascontiguousarray(rows)
    if pixel_format == "Mono8":
        out = cv2.cvtColor(contiguous, cv2.COLOR_GRAY2BGR)
    elif pixel_format == "Mono16":
        out = cv2.cvtColor((contiguous.view("<u2") >> 8).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    elif pixel_format == "RGB8":
        out = cv2.cvtColor(contiguous.reshape(height, width, 3), cv2.COLOR_RGB2BGR)
    elif pixel_format == "BGR8":
        out = contiguous.reshape(height, width, 3).copy()
    else:
        out = cv2.cvtColor(contiguous, _BAYER_TO_BGR[pixel_format])
    return np.asarray(out, dtype=np.uint8)


class FrameIdUnwrapper:
    """Turns a camera's wrapping frame ids into an increasing count from 0.

    GigE Vision 1.x block ids run 1 .. 65535 and wrap to 1; later protocols use 64-bit ids
    that never wrap. An id not greater than the previous one is taken as a wrap.

    Parameters
    ----------
    period : int
        How many distinct ids the counter has (65535 for GigE Vision 1.x).
    """

    def __init__(self, period: int = GEV1_ID_PERIOD) -> None:
        self.period = period
        self._first: int | None = None
        self._last = 0
        self._extended = 0

    def __call__(self, frame_id: int) -> int:
        """``seq`` of the frame with ``frame_id``: 0 for the first one seen."""
        if self._first is None:
            self._first = self._extended = frame_id
        else:
            step = frame_id - self._last
            if step <= 0:
                step += self.period
            self._extended += step
        self._last = frame_id
        return self._extended - self._first


def _load_aravis(camera: str) -> Any:
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise InputError(f"[cameras.{camera}].backend", f"{INSTALL_HELP} ({exc})") from exc
    return Aravis


def is_address(device: str) -> bool:
    """Whether ``device`` is an IP address (opened without discovery)."""
    try:
        ipaddress.ip_address(device)
    except ValueError:
        return False
    return True


class AravisSource:
    """An Aravis camera as a :class:`~workers.grabber.sources.FrameSource`.

    Parameters
    ----------
    camera : str
        The rig camera's name.
    device : str
        IP address, ``Fake_<n>`` or device id.
    settings : mapping
        The config table's other keys (see the module docstring), already validated.
    """

    def __init__(self, camera: str, device: str, settings: Mapping[str, Any]) -> None:
        self.camera = camera
        self.device = device
        self.settings = dict(settings)
        self.trigger_mode: str = self.settings.get("trigger", "free-run")
        self.pixel_format: str | None = self.settings.get("pixel_format")
        self._arv: Any = None
        self._cam: Any = None
        self._stream: Any = None
        self._unwrap = FrameIdUnwrapper()
        self._last_seq: int | None = None
        self._counts = {"completed": 0, "failed": 0, "gaps": 0, "triggers": 0}
        self._final_stream_stats: dict[str, int] = {}
        self._control_lost = False
        self._device: Any = None
        self._lost_handler: int | None = None

    def _on_control_lost(self, *_: Any) -> None:
        self._control_lost = True

    @property
    def where(self) -> str:
        return f"[cameras.{self.camera}]"

    # -- opening --------------------------------------------------------------
    def open(self) -> None:
        """Connect, configure, allocate the buffer pool and start acquisition."""
        arv = _load_aravis(self.camera)
        self._arv = arv
        from gi.repository import GLib

        try:
            self._cam = self._connect(arv)
            self._take_control()
            # A camera left acquiring by a predecessor that crashed (SIGKILL) keeps
            # streaming to the dead process's port: stop it first, so that the acquisition
            # started below streams here (a no-op on an idle camera).
            self._cam.stop_acquisition()
            # Called from Aravis's heartbeat thread when the GigE control channel is lost
            # (the camera was unplugged or rebooted): grab() then fails.
            self._device = self._cam.get_device()
            self._lost_handler = self._device.connect("control-lost", self._on_control_lost)
            self._configure(arv)
            payload = int(self._cam.get_payload())
            self._stream = self._cam.create_stream(None, None)
            for _ in range(int(self.settings.get("buffers", 8))):
                self._stream.push_buffer(arv.Buffer.new_allocate(payload))
            self._cam.start_acquisition()
        except GLib.Error as exc:
            self.close()
            raise InputError(f"{self.where}.device", f"Aravis camera {self.device!r}: "
                             f"{exc.message}") from exc
        except BaseException:
            # A refused setting: release the camera now (another process may want it).
            self.close()
            raise
        log.info("%s: %s %s (%s), %s, trigger %s", self.where, self._cam.get_vendor_name(),
                 self._cam.get_model_name(), self._cam.get_device_id(),
                 self._cam.get_pixel_format_as_string(), self.trigger_mode)

    def _connect(self, arv: Any) -> Any:
        if self.device.startswith("Fake_"):
            # Aravis's built-in fake camera: with the network interfaces disabled, listing
            # devices sends nothing.
            arv.disable_interface("GigEVision")
            arv.disable_interface("USB3Vision")
            arv.enable_interface("Fake")
            arv.update_device_list()
        elif is_address(self.device):
            # A previous Fake source in this process may have disabled it; enabling sends
            # nothing, and opening by address connects without discovery.
            arv.enable_interface("GigEVision")
        elif not self.settings.get("discovery", False):
            raise InputError(f"{self.where}.device",
                             f"{self.device!r} is not an IP address: finding a camera by id "
                             "runs GigE Vision discovery, which broadcasts on every network "
                             "interface; give its address, or set discovery = true")
        return arv.Camera.new(self.device)

    def _take_control(self) -> None:
        device = self._cam.get_device()
        if not hasattr(device, "is_controller") or device.is_controller():
            return  # a USB3 Vision or Fake camera, or already in control
        from gi.repository import GLib

        timeout_s = float(self.settings.get("control_timeout_s", CONTROL_TIMEOUT_S))
        log.info("%s: camera %r is controlled by another application (or by a grabber that "
                 "died, until the camera's heartbeat timeout): waiting up to %g s",
                 self.where, self.device, timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                # Each attempt is a GVCP write with Aravis's own retries (about 2 s); the
                # camera notices an expired heartbeat only when a packet arrives.
                if device.take_control():
                    log.info("%s: took control of camera %r", self.where, self.device)
                    return
            except GLib.Error as exc:
                log.debug("%s: take_control: %s", self.where, exc.message)
            if time.monotonic() >= deadline:
                raise RuntimeError(f"{self.where}.device: camera {self.device!r} is controlled "
                                   f"by another application (still after {timeout_s:g} s)")
            time.sleep(CONTROL_RETRY_S)

    def _configure(self, arv: Any) -> None:
        cam = self._cam
        s = self.settings
        if self.pixel_format is not None:
            available = list(cam.dup_available_pixel_formats_as_strings())
            if self.pixel_format not in available:
                raise InputError(f"{self.where}.pixel_format",
                                 f"{self.pixel_format!r} not offered by the camera "
                                 f"(it has {', '.join(available)})")
            cam.set_pixel_format_from_string(self.pixel_format)
        fmt = cam.get_pixel_format_as_string()
        if fmt not in PIXEL_FORMATS.values():
            raise InputError(f"{self.where}.pixel_format",
                             f"the camera sends {fmt}, which hulltrack cannot convert "
                             f"(choose one of {', '.join(PIXEL_FORMATS.values())})")
        if any(k in s for k in ("width", "height", "offset_x", "offset_y")):
            x, y, w, h = cam.get_region()
            cam.set_region(int(s.get("offset_x", x)), int(s.get("offset_y", y)),
                           int(s.get("width", w)), int(s.get("height", h)))
        cam.set_acquisition_mode(arv.AcquisitionMode.CONTINUOUS)
        if "exposure_us" in s:
            self._bounded("exposure_us", cam.get_exposure_time_bounds(),
                          cam.set_exposure_time, float(s["exposure_us"]))
        if "gain" in s:
            self._bounded("gain", cam.get_gain_bounds(), cam.set_gain, float(s["gain"]))
        if self.trigger_mode == "free-run":
            cam.clear_triggers()
            if "fps" in s:
                self._bounded("fps", cam.get_frame_rate_bounds(), cam.set_frame_rate,
                              float(s["fps"]))
        elif self.trigger_mode == "software":
            if not cam.is_software_trigger_supported():
                raise InputError(f"{self.where}.trigger", "the camera has no software trigger")
            cam.set_trigger("Software")
        else:
            line = str(s.get("trigger_line", "Line0"))
            sources = list(cam.dup_available_trigger_sources())
            if line not in sources:
                raise InputError(f"{self.where}.trigger_line",
                                 f"{line!r} is not a trigger source of the camera "
                                 f"(it has {', '.join(sources)})")
            cam.set_trigger(line)
            if "trigger_activation" in s:
                cam.get_device().set_string_feature_value("TriggerActivation",
                                                          str(s["trigger_activation"]))

    def _bounded(self, key: str, bounds: tuple[float, float], setter: Any, value: float) -> None:
        lo, hi = bounds
        if not lo <= value <= hi:
            raise InputError(f"{self.where}.{key}",
                             f"{value:g} is outside the camera's range {lo:g} .. {hi:g}")
        setter(value)

    # -- acquisition ----------------------------------------------------------
    def feature(self, name: str) -> str:
        """A GenICam feature's value as a string (e.g. ``TriggerSource``)."""
        if self._cam is None:
            raise RuntimeError(f"{self.camera}: not open")
        return str(self._cam.get_device().get_string_feature_value(name))

    def trigger(self) -> None:
        """Fire a software trigger (trigger = "software" only; a no-op otherwise)."""
        if self._cam is not None and self.trigger_mode == "software":
            self._cam.software_trigger()
            self._counts["triggers"] += 1

    def grab(self, timeout_s: float) -> GrabbedFrame | None:
        """The next complete frame within ``timeout_s`` seconds, else None.

        Broken buffers (the stream reports a status other than success) are counted as
        ``failed`` and returned to the pool.
        """
        if self._stream is None:
            raise RuntimeError(f"{self.camera}: not open")
        arv = self._arv
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            if self._control_lost:
                raise RuntimeError(f"{self.where}: lost the control of camera {self.device!r}")
            remaining_us = int((deadline - time.monotonic()) * 1e6)
            if remaining_us <= 0:
                return None
            buffer = self._stream.timeout_pop_buffer(remaining_us)
            if buffer is None:
                return None
            try:
                if buffer.get_status() != arv.BufferStatus.SUCCESS:
                    self._counts["failed"] += 1
                    continue
                return self._frame(buffer)
            finally:
                self._stream.push_buffer(buffer)

    def _frame(self, buffer: Any) -> GrabbedFrame:
        code = int(buffer.get_image_pixel_format())
        fmt = PIXEL_FORMATS.get(code)
        if fmt is None:
            raise InputError(self.where, f"buffer in unsupported pixel format 0x{code:08x}")
        image = to_bgr(buffer.get_image_data(), int(buffer.get_image_width()),
                       int(buffer.get_image_height()), fmt)
        frame_id = int(buffer.get_frame_id())
        seq = self._unwrap(frame_id)
        if self._last_seq is not None and seq > self._last_seq + 1:
            self._counts["gaps"] += seq - self._last_seq - 1
        self._last_seq = seq
        t_ns = int(buffer.get_system_timestamp()) or time.time_ns()
        self._counts["completed"] += 1
        return GrabbedFrame(seq=seq, t_ns=t_ns, image=image, camera=self.camera,
                            frame_id=frame_id)

    def _stream_stats(self) -> dict[str, int]:
        if self._stream is None:
            return dict(self._final_stream_stats)
        stream = self._stream
        # Each stream type has its own set of counters (the Fake stream has no packet
        # counters); asking for a missing one makes Aravis log a critical warning.
        infos = {stream.get_info_name(i): i for i in range(int(stream.get_n_infos()))}
        out = {}
        for key, info in (("stream_completed", "n_completed_buffers"),
                          ("stream_failed", "n_failures"), ("underruns", "n_underruns"),
                          ("timeouts", "n_timeouts"), ("missing_frames", "n_missing_frames"),
                          ("missing_packets", "n_missing_packets")):
            if info in infos:
                out[key] = int(stream.get_info_uint64(infos[info]))
        return out

    def stats(self) -> dict[str, int | float | str]:
        """Delivered and broken frames, id gaps, and the stream's own counters."""
        stream = self._stream_stats()
        out: dict[str, int | float | str] = {"backend": "aravis", **self._counts, **stream}
        out["failed"] = max(self._counts["failed"], stream.get("stream_failed", 0))
        out.setdefault("underruns", 0)
        out["dropped"] = self._counts["gaps"]
        return out

    def close(self) -> None:
        """Stop acquisition and release the camera (idempotent)."""
        if self._stream is not None:
            self._final_stream_stats = self._stream_stats()
        if self._cam is not None:
            try:
                self._cam.stop_acquisition()
            except Exception as exc:  # the camera may be gone already
                log.debug("%s: stop_acquisition: %s", self.where, exc)
        if self._device is not None and self._lost_handler is not None:
            # The handler would keep the device, and its GigE control channel, alive.
            self._device.disconnect(self._lost_handler)
        self._lost_handler = None
        # Dropping the references releases the device (and its GigE control channel).
        self._device = None
        self._stream = None
        self._cam = None


def from_spec(spec: Mapping[str, Any], camera_name: str, **_: Any) -> AravisSource:
    """An :class:`AravisSource` from a ``backend = "aravis"`` table (see the module).

    Validates every field first; then checks that PyGObject and Aravis can be imported.
    """
    device = spec_field(spec, "device", camera_name, str, required=True)
    settings: dict[str, Any] = {}
    for key in ("width", "height", "offset_x", "offset_y", "buffers"):
        value = spec_field(spec, key, camera_name, int)
        if value is not None:
            if value < (0 if key.startswith("offset") else 1):
                raise InputError(f"[cameras.{camera_name}].{key}", f"out of range: {value}")
            settings[key] = value
    for key in ("fps", "exposure_us", "gain", "gain_db"):
        value = spec_field(spec, key, camera_name, (int, float))
        if value is not None:
            settings["gain" if key == "gain_db" else key] = float(value)
    control_timeout_s = spec_field(spec, "control_timeout_s", camera_name, (int, float))
    if control_timeout_s is not None:
        if not 0.0 <= control_timeout_s <= 3600.0:
            raise InputError(f"[cameras.{camera_name}].control_timeout_s",
                             f"{control_timeout_s:g} is outside 0 .. 3600 s")
        settings["control_timeout_s"] = float(control_timeout_s)
    for key in ("pixel_format", "trigger_line", "trigger_activation"):
        value = spec_field(spec, key, camera_name, str)
        if value:  # "" is the config's "not set"
            settings[key] = value
    if settings.get("pixel_format") not in (None, *PIXEL_FORMATS.values()):
        raise InputError(f"[cameras.{camera_name}].pixel_format",
                         f"expected one of {', '.join(PIXEL_FORMATS.values())}, "
                         f"got {settings['pixel_format']!r}")
    trigger = spec_field(spec, "trigger", camera_name, str, "free-run")
    if trigger not in TRIGGERS:
        raise InputError(f"[cameras.{camera_name}].trigger",
                         f"expected one of {', '.join(TRIGGERS)}, got {trigger!r}")
    settings["trigger"] = trigger
    settings["discovery"] = spec_field(spec, "discovery", camera_name, bool, False)
    _load_aravis(camera_name)
    return AravisSource(camera_name, device, settings)
