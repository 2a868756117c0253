"""The service configuration: one TOML file, loaded and validated once at start-up.

:func:`load_config` reads a TOML file into a frozen :class:`ServiceConfig`; every error is
an :class:`~service.errors.InputError` naming the file and the field
(``configs/x.toml: [sync].timeout_ms: must be > 0``). Paths are relative to the config
file's folder. :func:`replay_config` builds the config of ``hulltrack replay`` from a take
and :func:`dump_config` writes any config back as TOML, so that every worker process reads
the same file (``hulltrack worker ROLE --config FILE``).

The fields, with their defaults, are documented in ``configs/replay.toml``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.errors import InputError

if TYPE_CHECKING:
    from service.calibration import Rig
    from service.take import Take

MODES = ("live", "replay")
PACES = ("fast", "realtime")
BACKENDS = ("replay", "opencv", "aravis", "firewire")
TRIGGERS = ("free-run", "software", "hardware")
MISSING = ("complete", "drop")
#: The joint-limit presets of ``workers.tracker.limits.PRESETS`` (not imported: the config
#: loader stays free of the numerical stack; a test keeps the two equal).
JOINT_LIMITS = ("anatomical", "athletic")
#: The output filter's weightings (``workers.tracker.tracker.SMOOTHING_KERNELS``, kept
#: equal by a test as above).
SMOOTHING_KERNELS = ("mean", "binomial")
ROLES = ("grabber", "segmentation", "reconstruction", "tracker", "output")


@dataclass(frozen=True)
class CameraConfig:
    """One camera: ``[[cameras]]``."""

    name: str
    backend: str = "replay"
    device: str | int = ""
    trigger: str = "free-run"
    trigger_line: str = "Line0"
    exposure_us: float | None = None
    gain_db: float | None = None
    fps: float | None = None
    pixel_format: str = ""
    buffers: int = 8
    endpoint: str = ""
    #: ``trigger = "software"``: how long after its trigger a frame may arrive (None: one
    #: trigger period, ``1 / fps``; workers/grabber/trigger.py).
    trigger_timeout_ms: float | None = None
    options: tuple[tuple[str, Any], ...] = ()

    def spec(self) -> dict[str, Any]:
        """The table :func:`workers.grabber.sources.make_source` takes (unset keys left out)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)
               if f.name not in ("options", "endpoint", "name")
               and getattr(self, f.name) not in (None, "")}
        out.update(dict(self.options))
        return out


#: Back-end specific camera keys, passed through to the back-end (which checks them).
BACKEND_KEYS = ("width", "height", "offset_x", "offset_y", "api", "fourcc", "discovery",
                "trigger_activation", "exposure", "camera", "control_timeout_s")


@dataclass(frozen=True)
class VolumeConfig:
    """The working volume and voxel grid: ``[volume]`` (min/max None: the take's)."""

    min: tuple[float, float, float] | None = None
    max: tuple[float, float, float] | None = None
    resolution: int = 128
    footprint: str = "cross"
    fov: str = "ignore"
    min_views: int = 0


@dataclass(frozen=True)
class Endpoints:
    """ZeroMQ endpoints: ``[endpoints]`` (fixed, so separate units find each other)."""

    frames: str = "tcp://127.0.0.1:5550"
    masks: str = "tcp://127.0.0.1:5551"
    hull: str = "tcp://127.0.0.1:5552"
    poses: str = "tcp://127.0.0.1:5553"
    publish: str = "tcp://127.0.0.1:5560"
    status: str = "tcp://127.0.0.1:5559"


@dataclass(frozen=True)
class SyncConfig:
    """Mask-set assembly: ``[sync]``."""

    timeout_ms: float = 200.0
    missing: str = "complete"
    min_cameras: int = 2


@dataclass(frozen=True)
class TrackerConfig:
    """``[tracker]``: the settings of ``hulltrack track``.

    ``smoothing`` is the width of the output's centred moving average with ``replay --pace
    fast`` (as ``track``); ``live_smoothing`` its width live (cameras, ``--pace realtime``),
    where a width w holds every pose (w - 1) / 2 frames: 1 (off) by default, so that the
    published pose is not 67 ms (two frames at 30 fps) late; ``smoothing_kernel`` the
    average's weights in both ("mean", equal, the paper's, or "binomial", 1 4 6 4 1 at
    width 5: docs/tracker.md, "Session 19"). ``shape_refit`` lets the
    tracker refit the body's lengths from bent frames (with 6 cameras or more the whole
    shape, with fewer the legs' split once a knee bends ``leg_refit_bend`` radians;
    docs/initialisation.md 3b and 3e); ``leg_refit_bend`` 0 turns the legs' one off.
    ``arm_cluster_trigger`` > 0 also searches an arm afresh when the hull voxels left
    unexplained beside it hold that fraction of the arm's own, on rigs of 6 cameras or
    more (``TrackerSettings.arm_search_cluster_fraction``; 0, off, by default: it helps
    upright motion and hurts acrobatics, docs/tracker.md "Session 15").
    """

    optimizer: str = "smd"
    sampling: str = "stochastic"
    colour: bool = True
    smoothing: int = 5
    live_smoothing: int = 1
    smoothing_kernel: str = "mean"
    seed: int = 0
    init_frames: int = 60
    reinit_after: int = 5
    limits: str = "anatomical"
    shape_refit: bool = True
    leg_refit_bend: float = 1.1
    arm_cluster_trigger: float = 0.0


@dataclass(frozen=True)
class OutputConfig:
    """``[outputs]``."""

    dir: Path | None = None
    jsonl: bool = True
    bvh: bool = True
    publish: bool = True
    #: The folder the grabbers write the raw frames to, as a take (``--record-take``).
    record_take: Path | None = None


@dataclass(frozen=True)
class RerunConfig:
    """``[rerun]``: sink spec of :mod:`service.rerun_adapter` (``off``, ``rrd:PATH``, ...)."""

    sink: str = "off"
    hull: bool = True
    every: int = 1


@dataclass(frozen=True)
class SupervisorConfig:
    """``[supervisor]``."""

    heartbeat_s: float = 0.5
    heartbeat_timeout_s: float = 20.0
    max_restarts: int = 3
    backoff_s: float = 0.5
    stop_timeout_s: float = 5.0


@dataclass(frozen=True)
class TransportConfig:
    """``[transport]``: queue depths (messages) per socket."""

    hwm_live: int = 2
    hwm_fast: int = 4


@dataclass(frozen=True)
class ServiceConfig:
    """The whole service.

    Attributes
    ----------
    path : Path or None
        The file it was read from.
    mode : {"live", "replay"}
    take : Path or None
        Replay: the take folder.
    pace : {"fast", "realtime"}
        Replay: as fast as the pipeline consumes (back-pressure, nothing lost) or at the
        take's fps (drop-oldest, like live cameras).
    rig : Path or None
        The rig file (replay: None means the take's).
    """

    path: Path | None = None
    mode: str = "live"
    take: Path | None = None
    pace: str = "fast"
    rig: Path | None = None
    cameras: tuple[CameraConfig, ...] = ()
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    endpoints: Endpoints = field(default_factory=Endpoints)
    segmentation_workers: int = 1
    sync: SyncConfig = field(default_factory=SyncConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    outputs: OutputConfig = field(default_factory=OutputConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)

    @property
    def live(self) -> bool:
        """Drop-oldest (live cameras, paced replay) rather than back-pressure."""
        return self.mode == "live" or self.pace == "realtime"

    @property
    def camera_names(self) -> list[str]:
        """The cameras, in config order."""
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> CameraConfig:
        """The camera called ``name``."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise InputError(self.path or "config", f"no camera {name!r} in [[cameras]]")

    def frame_endpoints(self) -> dict[str, list[str]]:
        """Grabber endpoints -> their cameras (one grabber process per endpoint)."""
        out: dict[str, list[str]] = {}
        for c in self.cameras:
            out.setdefault(c.endpoint or self.endpoints.frames, []).append(c.name)
        return out


class _Fields:
    """Typed access to one TOML table, with errors naming ``file: [table].key``."""

    def __init__(self, source: str, table: str, data: Any) -> None:
        self.source = source
        self.table = table
        if not isinstance(data, dict):
            raise InputError(source, f"[{table}] must be a table")
        self.data: dict[str, Any] = dict(data)

    def name(self, key: str) -> str:
        return f"[{self.table}].{key}" if self.table else key

    def error(self, key: str, problem: str) -> InputError:
        return InputError(f"{self.source}: {self.name(key)}", problem)

    def get(self, key: str, kind: type | tuple[type, ...], default: Any) -> Any:
        if key not in self.data:
            return default
        value = self.data.pop(key)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, bool) and kind in (int, float):
            raise self.error(key, f"{value!r} is not a number")
        if kind is dict and not isinstance(value, dict):
            raise self.error(key, "must be a table")
        if not isinstance(value, kind):
            names = (kind,) if isinstance(kind, type) else kind
            raise self.error(key, f"{value!r} is not {' or '.join(k.__name__ for k in names)}")
        return value

    def choice(self, key: str, choices: tuple[str, ...], default: str) -> str:
        value = self.get(key, str, default)
        if value not in choices:
            raise self.error(key, f"{value!r} is not one of {', '.join(choices)}")
        return str(value)

    def positive(self, key: str, kind: type, default: Any, minimum: float = 0,
                 strict: bool = True) -> Any:
        value = self.get(key, kind, default)
        if value is not None and (value <= minimum if strict else value < minimum):
            raise self.error(key, f"{value} must be {'>' if strict else '>='} {minimum}")
        return value

    def path(self, key: str, base: Path) -> Path | None:
        value = self.get(key, str, None)
        if value is None or value == "":
            return None
        p = Path(value).expanduser()
        return p if p.is_absolute() else base / p

    def vector(self, key: str) -> tuple[float, float, float] | None:
        value = self.get(key, list, None)
        if value is None:
            return None
        if len(value) != 3 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                      for v in value):
            raise self.error(key, f"{value!r} is not three numbers (metres)")
        return (float(value[0]), float(value[1]), float(value[2]))

    def done(self) -> None:
        if self.data:
            raise self.error(sorted(self.data)[0], "unknown field")


def _endpoint(f: _Fields, key: str, default: str) -> str:
    value = f.get(key, str, default)
    scheme, sep, rest = value.partition("://")
    if not sep or scheme not in ("tcp", "ipc", "inproc") or not rest:
        raise f.error(key, f"{value!r} is not a ZeroMQ endpoint (tcp://HOST:PORT or ipc://PATH)")
    if scheme == "tcp":
        host, colon, port = rest.rpartition(":")
        if not colon or not port.isdigit() or not 0 < int(port) < 65536 or host in ("", "*"):
            raise f.error(key, f"{value!r}: need an explicit host and port "
                          "(never an OS-chosen port)")
    return value


def parse_config(data: Mapping[str, Any], source: str, base: Path,
                 path: Path | None = None) -> ServiceConfig:
    """Validate a parsed TOML document (see :func:`load_config`)."""
    top = _Fields(source, "", data)
    mode = top.choice("mode", MODES, "live")
    rig = top.path("rig", base)

    rp = _Fields(source, "replay", top.get("replay", dict, {}))
    take = rp.path("take", base)
    pace = rp.choice("pace", PACES, "fast")
    rp.done()
    if mode == "replay" and take is None:
        raise InputError(f"{source}: [replay].take", "replay mode needs the take folder")

    cameras = []
    raw_cameras = top.get("cameras", list, [])
    for i, raw in enumerate(raw_cameras):
        c = _Fields(source, f"cameras.{i}", raw)
        name = c.get("name", str, "")
        if not name or "/" in name:
            raise c.error("name", f"{name!r}: need a camera name without '/'")
        device = c.get("device", (str, int), "")
        options = tuple((k, c.data.pop(k)) for k in BACKEND_KEYS if k in c.data)
        exposure = c.positive("exposure_us", float, None)
        cameras.append(CameraConfig(
            name=name, backend=c.choice("backend", BACKENDS, "replay" if mode == "replay"
                                        else "opencv"),
            device=device, trigger=c.choice("trigger", TRIGGERS, "free-run"),
            trigger_line=c.get("trigger_line", str, "Line0"), exposure_us=exposure,
            gain_db=c.get("gain_db", float, None), fps=c.positive("fps", float, None),
            pixel_format=c.get("pixel_format", str, ""),
            buffers=c.positive("buffers", int, 8),
            trigger_timeout_ms=c.positive("trigger_timeout_ms", float, None),
            endpoint=_endpoint(c, "endpoint", "") if "endpoint" in c.data else "",
            options=options))
        c.done()
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{source}: [[cameras]]", f"camera {dup!r} appears twice")
    if mode == "live" and not cameras:
        raise InputError(f"{source}: [[cameras]]", "live mode needs at least one camera")

    v = _Fields(source, "volume", top.get("volume", dict, {}))
    vmin, vmax = v.vector("min"), v.vector("max")
    if (vmin is None) != (vmax is None):
        raise v.error("max" if vmax is None else "min", "give both min and max, or neither")
    if vmin is not None and vmax is not None and not all(a < b for a, b in zip(vmin, vmax,
                                                                               strict=True)):
        raise v.error("max", "must be greater than min on every axis")
    fov = v.get("fov", str, "ignore")
    if fov not in ("ignore", "carve"):
        raise v.error("fov", f"{fov!r} is not one of ignore, carve")
    min_views = v.get("min_views", int, 0)
    if min_views < 0:
        raise v.error("min_views", f"{min_views} must be >= 0 (0: min(4, cameras))")
    volume = VolumeConfig(vmin, vmax, v.positive("resolution", int, 128, 7),
                          v.get("footprint", str, "cross"), fov, min_views)
    v.done()
    if volume.min is None and mode == "live":
        raise InputError(f"{source}: [volume].min", "live mode needs the working volume")

    e = _Fields(source, "endpoints", top.get("endpoints", dict, {}))
    d = Endpoints()
    endpoints = Endpoints(**{f.name: _endpoint(e, f.name, getattr(d, f.name))
                             for f in fields(Endpoints)})
    e.done()
    used = [getattr(endpoints, f.name) for f in fields(Endpoints)]
    for ep in used:
        if used.count(ep) > 1:
            raise InputError(f"{source}: [endpoints]", f"{ep} is used by two sockets")
    for cam in cameras:
        if cam.endpoint and cam.endpoint != endpoints.frames and cam.endpoint in used:
            raise InputError(f"{source}: [cameras.{cam.name}].endpoint",
                             f"{cam.endpoint} is already another socket's endpoint")
    # One trigger clock per grabber process (per frames endpoint) fires its software
    # triggers: its cameras' fps is its rate, so they must have one, and the same one.
    rates: dict[str, tuple[str, float]] = {}
    for cam in cameras:
        if cam.trigger != "software":
            continue
        if cam.fps is None:
            raise InputError(f"{source}: [cameras.{cam.name}].fps",
                             "a software-triggered camera needs the trigger rate (fps)")
        other = rates.setdefault(cam.endpoint or endpoints.frames, (cam.name, cam.fps))
        if other[1] != cam.fps:
            raise InputError(f"{source}: [cameras.{cam.name}].fps",
                             f"{cam.fps:g} differs from {other[0]}'s {other[1]:g}: the "
                             "software-triggered cameras of one grabber share one trigger clock")

    s = _Fields(source, "segmentation", top.get("segmentation", dict, {}))
    workers = s.positive("workers", int, 1)
    s.done()

    y = _Fields(source, "sync", top.get("sync", dict, {}))
    sync = SyncConfig(y.positive("timeout_ms", float, 200.0),
                      y.choice("missing", MISSING, "complete"),
                      y.positive("min_cameras", int, 2))
    y.done()

    t = _Fields(source, "tracker", top.get("tracker", dict, {}))
    tracker = TrackerConfig(
        optimizer=t.choice("optimizer", ("smd", "lm"), "smd"),
        sampling=t.choice("sampling", ("stochastic", "deterministic"), "stochastic"),
        colour=t.get("colour", bool, True), smoothing=t.positive("smoothing", int, 5),
        live_smoothing=t.positive("live_smoothing", int, 1),
        smoothing_kernel=t.choice("smoothing_kernel", SMOOTHING_KERNELS, "mean"),
        seed=t.get("seed", int, 0), init_frames=t.positive("init_frames", int, 60),
        reinit_after=t.positive("reinit_after", int, 5),
        limits=t.choice("limits", JOINT_LIMITS, "anatomical"),
        shape_refit=t.get("shape_refit", bool, True),
        leg_refit_bend=t.positive("leg_refit_bend", float, 1.1, strict=False),
        arm_cluster_trigger=t.positive("arm_cluster_trigger", float, 0.0, strict=False))
    if tracker.leg_refit_bend > math.pi:
        raise t.error("leg_refit_bend", f"{tracker.leg_refit_bend} must be <= pi (radians)")
    if tracker.smoothing % 2 == 0:
        raise t.error("smoothing", f"{tracker.smoothing} must be odd")
    if tracker.live_smoothing % 2 == 0:
        raise t.error("live_smoothing", f"{tracker.live_smoothing} must be odd")
    t.done()

    o = _Fields(source, "outputs", top.get("outputs", dict, {}))
    outputs = OutputConfig(o.path("dir", base), o.get("jsonl", bool, True),
                           o.get("bvh", bool, True), o.get("publish", bool, True),
                           o.path("record_take", base))
    o.done()

    r = _Fields(source, "rerun", top.get("rerun", dict, {}))
    sink = r.get("sink", str, "off")
    if sink.startswith("rrd:") and not Path(sink[4:]).is_absolute():
        sink = f"rrd:{base / sink[4:]}"
    rerun = RerunConfig(sink, r.get("hull", bool, True), r.positive("every", int, 1))
    r.done()
    if sink != "off":
        from service.rerun_adapter import parse_sinks

        try:
            parse_sinks(sink)
        except (ValueError, InputError) as exc:
            raise InputError(f"{source}: [rerun].sink", str(exc)) from None

    u = _Fields(source, "supervisor", top.get("supervisor", dict, {}))
    supervisor = SupervisorConfig(
        u.positive("heartbeat_s", float, 0.5), u.positive("heartbeat_timeout_s", float, 20.0),
        u.positive("max_restarts", int, 3, 0, strict=False),
        u.positive("backoff_s", float, 0.5, 0, strict=False),
        u.positive("stop_timeout_s", float, 5.0))
    u.done()
    if supervisor.heartbeat_timeout_s <= supervisor.heartbeat_s:
        raise u.error("heartbeat_timeout_s", "must exceed heartbeat_s")

    x = _Fields(source, "transport", top.get("transport", dict, {}))
    transport = TransportConfig(x.positive("hwm_live", int, 2), x.positive("hwm_fast", int, 4))
    x.done()
    top.done()
    return ServiceConfig(path=path, mode=mode, take=take, pace=pace, rig=rig,
                         cameras=tuple(cameras), volume=volume, endpoints=endpoints,
                         segmentation_workers=workers, sync=sync, tracker=tracker,
                         outputs=outputs, rerun=rerun, supervisor=supervisor,
                         transport=transport)


def load_config(path: str | Path) -> ServiceConfig:
    """Read and validate a service config (see ``configs/replay.toml`` for the fields).

    Replay configs without ``[[cameras]]`` take the take's cameras; without ``rig`` and
    ``[volume]`` min/max, the take's rig and volume.

    Raises
    ------
    InputError
        Naming the file and the field.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(p, "no such config file") from None
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(p, f"not TOML: {exc}") from None
    config = parse_config(data, str(p), p.resolve().parent, p)
    return complete_config(config)


def complete_config(config: ServiceConfig) -> ServiceConfig:
    """Fill replay defaults from the take; check cameras against the rig."""
    from service.calibration import Rig

    source = str(config.path or "config")
    record = config.outputs.record_take
    if record is not None and config.take is not None \
            and record.resolve() == config.take.resolve():
        raise InputError(f"{source}: [outputs].record_take",
                         f"{record} is the take being replayed")
    if config.mode == "replay":
        assert config.take is not None
        from service.take import Take

        take = Take.open(config.take)
        try:
            if not config.cameras:
                config = replace(config, cameras=tuple(
                    CameraConfig(name, backend="replay") for name in take.camera_names))
            if config.volume.min is None:
                lo, hi = take.volume.min, take.volume.max
                config = replace(config, volume=replace(
                    config.volume, min=(float(lo[0]), float(lo[1]), float(lo[2])),
                    max=(float(hi[0]), float(hi[1]), float(hi[2]))))
            rig_names = list(take.rig) if config.rig is None else None
        finally:
            take.close()
    else:
        rig_names = None
    if rig_names is None:
        if config.rig is None:
            raise InputError(f"{source}: rig", "live mode needs the rig file")
        rig_names = list(Rig.load(config.rig))
    unknown = [n for n in config.camera_names if n not in rig_names]
    if unknown:
        raise InputError(f"{source}: [[cameras]]", f"camera(s) {', '.join(unknown)} not in "
                         f"the rig (which has {', '.join(rig_names)})")
    return config


def service_rig(config: ServiceConfig, take: Take | None = None) -> Rig | None:
    """The rig the service runs with: the config's ``rig``, else the replayed take's.

    Parameters
    ----------
    config : ServiceConfig
    take : Take, optional
        The config's take, already open (it is not opened again).

    Returns
    -------
    Rig or None
        None when the config names neither a rig nor a take.
    """
    from service.calibration import Rig

    if config.rig is not None:
        return Rig.load(config.rig)
    if take is not None:
        return take.rig
    if config.take is None:
        return None
    from service.take import Take

    with Take.open(config.take) as opened:
        return opened.rig


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _table(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)
            if getattr(obj, f.name) is not None and getattr(obj, f.name) != ""}


def dump_config(config: ServiceConfig, path: str | Path) -> None:
    """Write ``config`` as a TOML file that :func:`load_config` reads back to an equal config."""
    lines = [f"mode = {_toml_value(config.mode)}"]
    if config.rig is not None:
        lines.append(f"rig = {_toml_value(config.rig)}")
    tables: dict[str, dict[str, Any]] = {
        "replay": {"take": config.take, "pace": config.pace} if config.take else {},
        "volume": _table(config.volume), "endpoints": _table(config.endpoints),
        "segmentation": {"workers": config.segmentation_workers}, "sync": _table(config.sync),
        "tracker": _table(config.tracker), "outputs": _table(config.outputs),
        "rerun": _table(config.rerun), "supervisor": _table(config.supervisor),
        "transport": _table(config.transport)}
    for name, table in tables.items():
        if table:
            lines.append(f"\n[{name}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    for cam in config.cameras:
        lines.append("\n[[cameras]]")
        table = _table(cam)
        table.update(dict(table.pop("options", ())))
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def ipc_endpoints(folder: str | Path) -> Endpoints:
    """IPC endpoints in ``folder`` (one host: no ports to collide, a little faster than TCP)."""
    f = Path(folder)
    return Endpoints(**{n.name: f"ipc://{f / n.name}" for n in fields(Endpoints)})


def replay_config(take: str | Path, out: str | Path, pace: str = "fast",
                  endpoints: Endpoints | None = None, rerun_sink: str = "off",
                  segmentation_workers: int = 1, tracker: TrackerConfig | None = None,
                  resolution: int = 128, publish: bool = False,
                  supervisor: SupervisorConfig | None = None,
                  record_take: str | Path | None = None) -> ServiceConfig:
    """The config of ``hulltrack replay TAKE --out DIR`` (completed from the take)."""
    if pace not in PACES:
        raise InputError("--pace", f"{pace!r} is not one of {', '.join(PACES)}")
    config = ServiceConfig(
        mode="replay", take=Path(take).resolve(), pace=pace,
        volume=VolumeConfig(resolution=resolution),
        endpoints=endpoints or Endpoints(), segmentation_workers=segmentation_workers,
        tracker=tracker or TrackerConfig(),
        outputs=OutputConfig(dir=Path(out).resolve(), publish=publish,
                             record_take=(Path(record_take).resolve()
                                          if record_take is not None else None)),
        rerun=RerunConfig(rerun_sink), supervisor=supervisor or SupervisorConfig())
    return complete_config(config)


__all__ = ["BACKENDS", "MODES", "PACES", "ROLES", "CameraConfig", "Endpoints", "OutputConfig",
           "RerunConfig", "ServiceConfig", "SupervisorConfig", "SyncConfig", "TrackerConfig",
           "TransportConfig", "VolumeConfig", "dump_config", "ipc_endpoints", "load_config",
           "parse_config", "replay_config", "service_rig"]
