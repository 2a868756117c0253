"""The service config: the example configs parse, errors name the field, dump/load round-trips."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from service.config import (
    ServiceConfig,
    dump_config,
    ipc_endpoints,
    load_config,
    parse_config,
    replay_config,
)
from service.errors import InputError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _parse(text: str, base: Path = Path("/base")) -> ServiceConfig:
    data = tomllib.loads(text)
    if "mode" not in data:  # a replay needs nothing else, so the case's own field fails
        data["mode"] = "replay"
        data.setdefault("replay", {"take": "t"})
    return parse_config(data, "x.toml", base)


@pytest.mark.parametrize("name", ["replay.toml", "aravis-4cam.toml", "webcam.toml",
                                  "two-host.toml"])
def test_example_configs_parse(name: str) -> None:
    path = CONFIGS / name
    config = parse_config(tomllib.loads(path.read_text()), str(path), path.parent, path)
    if name == "replay.toml":
        assert config.mode == "replay" and config.take == CONFIGS / "../hulltrack-demo/take"
    else:
        assert config.mode == "live" and len(config.cameras) >= 2
        assert config.rig is not None and config.rig.parent == CONFIGS
    if name == "aravis-4cam.toml":
        cam = config.camera("cam2")
        assert (cam.backend, cam.device, cam.trigger, cam.exposure_us) == (
            "aravis", "192.168.10.23", "hardware", 8000.0)
        assert cam.spec()["width"] == 640 and config.segmentation_workers == 2
    if name == "two-host.toml":
        assert config.frame_endpoints() == {"tcp://10.0.0.1:5550": ["cam0", "cam1", "cam2",
                                                                    "cam3"]}
    if name == "webcam.toml":
        assert config.camera("cam1").device == 2


def test_every_example_field_is_commented() -> None:
    for path in CONFIGS.glob("*.toml"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if "=" in line and not line.lstrip().startswith("#"):
                # Repeated camera tables document their fields once, on the first camera.
                first_camera_done = line.split("=")[0].strip() in _first_camera_keys(path, n)
                assert "#" in line or first_camera_done, f"{path.name}:{n}: {line}"


def _first_camera_keys(path: Path, upto: int) -> set[str]:
    keys: set[str] = set()
    lines = path.read_text().splitlines()[: upto - 1]
    for line in lines:
        if "=" in line and "#" in line:
            keys.add(line.split("=")[0].strip())
    return keys


@pytest.mark.parametrize(("text", "field", "problem"), [
    ('mode = "dance"', "mode", "not one of live, replay"),
    ('mode = "replay"', "[replay].take", "needs the take"),
    ('mode = "live"\n[[cameras]]\nname = "a"\nbackend = "gopro"', "[cameras.0].backend",
     "'gopro' is not one of"),
    ('mode = "live"\n[[cameras]]\nname = "a"\nexposure_us = -1', "[cameras.0].exposure_us",
     "must be > 0"),
    ('mode = "live"\n[[cameras]]\nname = "a"\nfps = true', "[cameras.0].fps", "not a number"),
    ('mode = "live"\n[[cameras]]\nname = "a"\n[[cameras]]\nname = "a"', "[[cameras]]",
     "'a' appears twice"),
    ('mode = "live"\n[[cameras]]\nname = "a"\ncolour = 3', "[cameras.0].colour",
     "unknown field"),
    ('mode = "live"\n[[cameras]]\nname = "a"', "[volume].min", "needs the working volume"),
    ('[endpoints]\nframes = "tcp://127.0.0.1:0"', "[endpoints].frames", "explicit host and port"),
    ('[endpoints]\nmasks = "udp://x"', "[endpoints].masks", "not a ZeroMQ endpoint"),
    ('[endpoints]\nmasks = "tcp://127.0.0.1:5550"', "[endpoints]", "used by two sockets"),
    ("[sync]\ntimeout_ms = 0", "[sync].timeout_ms", "must be > 0"),
    ('[sync]\nmissing = "wait"', "[sync].missing", "not one of complete, drop"),
    ("[tracker]\nsmoothing = 4", "[tracker].smoothing", "must be odd"),
    ('[tracker]\nlimits = "yoga"', "[tracker].limits", "not one of anatomical, athletic"),
    ('[tracker]\nsmoothing_kernel = "median"', "[tracker].smoothing_kernel",
     "not one of mean, binomial"),
    ("[tracker]\nleg_refit_bend = -0.5", "[tracker].leg_refit_bend", "must be >= 0"),
    ("[tracker]\nleg_refit_bend = 4.0", "[tracker].leg_refit_bend", "must be <= pi"),
    ("[tracker]\narm_cluster_trigger = -0.1", "[tracker].arm_cluster_trigger", "must be >= 0"),
    ("[tracker]\nshape_refit = 1", "[tracker].shape_refit", "is not bool"),
    ("[supervisor]\nheartbeat_timeout_s = 0.1", "[supervisor].heartbeat_timeout_s",
     "must exceed heartbeat_s"),
    ("[volume]\nmin = [0, 0, 0]\nmax = [1, 1]", "[volume].max", "three numbers"),
    ("[volume]\nmin = [0, 0, 0]\nmax = [1, -1, 1]", "[volume].max", "greater than min"),
    ('[volume]\nfov = "crop"', "[volume].fov", "not one of ignore, carve"),
    ("[volume]\nmin_views = -1", "[volume].min_views", "must be >= 0"),
    ('[rerun]\nsink = "nonsense"', "[rerun].sink", ""),
    ("tracker = 3", "tracker", "must be a table"),
    ("colour = true", "colour", "unknown field"),
])
def test_errors_name_the_field(text: str, field: str, problem: str) -> None:
    with pytest.raises(InputError) as info:
        _parse(text)
    assert info.value.source.startswith("x.toml")
    assert field in str(info.value) and problem in str(info.value)


def test_joint_limit_presets_reach_the_tracker() -> None:
    from service.config import JOINT_LIMITS
    from workers.tracker.limits import PRESETS, JointLimits
    from workers.tracker.process import pipeline_settings

    assert JOINT_LIMITS == PRESETS
    assert _parse("").tracker.limits == "anatomical"
    athletic = _parse('[tracker]\nlimits = "athletic"')
    assert pipeline_settings(athletic).tracker.limits == JointLimits.athletic()
    assert pipeline_settings(_parse("")).tracker.limits == JointLimits()


def test_smoothing_kernels_reach_the_tracker() -> None:
    from service.config import SMOOTHING_KERNELS
    from workers.tracker.process import pipeline_settings
    from workers.tracker.tracker import SMOOTHING_KERNELS as TRACKER_KERNELS

    assert SMOOTHING_KERNELS == TRACKER_KERNELS
    assert pipeline_settings(_parse("")).tracker.smoothing_kernel == "mean"
    binomial = _parse('[tracker]\nsmoothing_kernel = "binomial"')
    assert pipeline_settings(binomial).tracker.smoothing_kernel == "binomial"


def test_shape_refit_settings_reach_the_tracker() -> None:
    from workers.tracker.pipeline import PipelineSettings
    from workers.tracker.process import pipeline_settings

    default = pipeline_settings(_parse(""))
    assert default.refit_after == PipelineSettings.refit_after > 0
    assert default.leg_refit_bend == 1.1
    off = pipeline_settings(_parse("[tracker]\nshape_refit = false\nleg_refit_bend = 0"))
    assert off.refit_after == 0 and off.leg_refit_bend == 0.0
    assert default.tracker.arm_search_cluster_fraction is None
    on = pipeline_settings(_parse("[tracker]\narm_cluster_trigger = 0.26"))
    assert on.tracker.arm_search_cluster_fraction == 0.26


def test_load_config_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("mode = = 1")
    with pytest.raises(InputError, match="not TOML"):
        load_config(bad)
    live = tmp_path / "live.toml"
    live.write_text('mode = "live"\nrig = "nowhere.toml"\n[[cameras]]\nname = "a"\n'
                    "[volume]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\n")
    with pytest.raises(InputError, match=r"nowhere\.toml"):
        load_config(live)


@pytest.fixture(scope="module")
def tiny_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cfg") / "take"
    subprocess.run([sys.executable, "-m", "service.cli", "synth", str(out), "--frames", "2",
                    "--cameras", "2", "--size", "96x72"], check=True, capture_output=True)
    return out


def test_replay_config_round_trips_through_toml(tiny_take: Path, tmp_path: Path) -> None:
    config = replay_config(tiny_take, tmp_path / "out", "realtime",
                           endpoints=ipc_endpoints(tmp_path / "s"), segmentation_workers=2,
                           rerun_sink=f"rrd:{tmp_path / 'x.rrd'}")
    assert config.camera_names == ["cam0", "cam1"] and config.live
    assert config.volume.min is not None
    path = tmp_path / "service.toml"
    dump_config(config, path)
    again = load_config(path)
    assert again == ServiceConfig(**{**config.__dict__, "path": path})


def test_cameras_must_be_in_the_rig(tiny_take: Path, tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(f'mode = "replay"\n[replay]\ntake = "{tiny_take}"\n'
                    '[[cameras]]\nname = "cam7"\nbackend = "replay"\n')
    with pytest.raises(InputError, match=r"\[\[cameras\]\]: camera\(s\) cam7 not in the rig"):
        load_config(path)


def test_service_rig_is_the_config_s_else_the_take_s(tiny_take: Path, tmp_path: Path) -> None:
    # One rule for every process: the config's rig file wins, a replay falls back on its
    # take's, and without either there is none.
    from dataclasses import replace

    from service.calibration import Rig
    from service.config import ServiceConfig, service_rig
    from service.take import Take

    replay = ServiceConfig(path=None, mode="replay", take=tiny_take)
    with Take.open(tiny_take) as take:
        take_rig = take.rig
        assert service_rig(replay, take) is take.rig
    assert list(service_rig(replay) or []) == list(take_rig)
    own = Rig([next(iter(take_rig.values()))])
    own.save(tmp_path / "rig.toml")
    chosen = service_rig(replace(replay, rig=tmp_path / "rig.toml"))
    assert chosen is not None and list(chosen) == list(own)
    assert service_rig(ServiceConfig(path=None, mode="live")) is None
