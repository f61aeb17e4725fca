"""runtime.config: the daemon's configuration file — one-line errors naming the key, overrides, print/reload."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from runtime.config import (
    ConfigFileError,
    ControllerKind,
    GcsLostAction,
    RuntimeConfig,
    load_config,
    to_toml,
)
from runtime.core.vehicle import builtin
from runtime.daemon import build_parser, default_weights
from tests.vehicles import MICRO_LIMITS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "runtime.example.toml"


def write(tmp_path: Path, text: str, name: str = "runtime.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_the_daemon_with_no_options_runs_on_the_config_defaults() -> None:
    from runtime.daemon import settings_of

    args = build_parser().parse_args(["model.onnx", "--port", "/dev/null"])
    assert settings_of(args) == RuntimeConfig().merged({"model.path": "model.onnx", "link.port": "/dev/null"})
    cfg = RuntimeConfig()
    help_text = " ".join(build_parser().format_help().split())
    for option, value in (("--baud", cfg.link.baud), ("--samples", cfg.controller.samples),
                          ("--duration", cfg.mission.duration_s), ("--ort-threads", cfg.model.ort_threads),
                          ("--status-every", cfg.status.every_s), ("--max-overruns", cfg.status.max_overrun_fraction),
                          ("--temperature", cfg.controller.temperature), ("--seed", cfg.controller.seed),
                          ("--disturbance-tau", cfg.controller.disturbance_time_constant_s)):  # fmt: skip
        shown = re.search(rf"{option} \S+ [^()]*\(default ([0-9.]+)", help_text)
        assert shown and float(shown.group(1)) == value, (option, shown and shown.group(0))
    c = cfg.controller
    assert c.kind is ControllerKind.MPPI and cfg.mission.name == "zigzag" and cfg.mission.thrust is None
    assert c.noise_std(MICRO_LIMITS) == pytest.approx((0.0, math.radians(6), math.radians(6)))  # 15 % of a ±40° fin
    micro = builtin("micro_auv").actuators
    for variant in ("attitude", "6dof"):
        assert c.weights(variant, micro) == default_weights(variant, micro)
    remus = builtin("remus100").actuators
    assert c.weights("attitude", remus) == default_weights("attitude", remus)
    assert c.noise_std(remus)[1] == pytest.approx(0.15 * math.radians(13.6))
    assert cfg.gcs.url is None and cfg.gcs.on_gcs_lost is GcsLostAction.HOLD and cfg.vehicle is None
    assert c.disturbance == "observer" and c.action_reference == "trim"  # offset-free MPPI by default
    for option, value in (("--disturbance", c.disturbance), ("--action-reference", c.action_reference)):
        assert re.search(rf"{option} {{[a-z,]+}} .*\(default {value}\)", help_text), option


def test_the_example_file_loads(tmp_path: Path) -> None:
    cfg = load_config(EXAMPLE)
    assert cfg.link.port == "/dev/auv-board"
    assert cfg.link.signing_key == str(ROOT / "deploy" / "board.key")  # relative to the file's folder
    assert cfg.gcs.url == "udpin:0.0.0.0:14550" and cfg.logs.tlog == "/var/log/auv-runtime/board.tlog"
    cfg.check_vehicle(builtin(cfg.vehicle).actuators)
    # every other setting is the default
    defaults = RuntimeConfig()
    assert cfg.controller == defaults.controller and cfg.status == defaults.status and cfg.mission == defaults.mission


def test_print_then_reload_gives_an_equal_config(tmp_path: Path) -> None:
    (tmp_path / "conf").mkdir()
    p = write(tmp_path / "conf", """
        vehicle = "vehicles/mine.toml"
        [link]
        port = "/dev/ttyUSB0"
        signing_key = "keys/board.key"
        [model]
        path = "../models/m.rollout.onnx"
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        dt_s = 1
        [controller]
        kind = "pid"
        q_s = [1, 2, 3, 0, 0.5, 1e-06]
        [mission]
        name = "plans/survey.csv"
        duration_s = 600
        thrust = -3.5
        [logs]
        tlog = "/var/log/x \\"quoted\\" é.tlog"
        [gcs]
        url = "udpout:192.168.2.1:14550"
        on_gcs_lost = "end"
    """.replace("\n        ", "\n"))  # fmt: skip
    cfg = load_config(p)
    assert cfg.vehicle == str(tmp_path / "conf" / "vehicles" / "mine.toml")
    assert cfg.model.path == str(tmp_path / "models" / "m.rollout.onnx")
    assert cfg.mission.name == str(tmp_path / "conf" / "plans" / "survey.csv")
    assert cfg.controller.kind is ControllerKind.PID and cfg.model.dt_s == 1.0 and cfg.mission.duration_s == 600.0
    printed = write(tmp_path, to_toml(cfg), "printed.toml")  # elsewhere: the absolute paths still hold
    assert load_config(printed) == cfg
    assert load_config(write(tmp_path, to_toml(RuntimeConfig()), "defaults.toml")) == RuntimeConfig()
    assert load_config(write(tmp_path, "", "empty.toml")) == RuntimeConfig()


def test_builtin_names_stay_names(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, 'vehicle = "remus100"\n[mission]\nname = "sysid"\n'))
    assert (cfg.vehicle, cfg.mission.name) == ("remus100", "sysid")


def test_overrides_win_and_are_validated() -> None:
    cfg = RuntimeConfig().merged({"controller.samples": 500, "link.port": "/dev/ttyS1", "vehicle": "remus100",
                                  "gcs.on_gcs_lost": "end", "mission.thrust": None})  # fmt: skip
    assert (cfg.controller.samples, cfg.link.port, cfg.vehicle) == (500, "/dev/ttyS1", "remus100")
    assert cfg.gcs.on_gcs_lost is GcsLostAction.END and cfg.mission.thrust is None  # None: not given, unchanged
    assert cfg.controller.temperature == 0.5 and cfg.controller.antithetic  # the rest of the section stays
    with pytest.raises(ConfigFileError, match=r"^controller\.samples=0: expected an integer in \[2, 100000\]$"):
        cfg.merged({"controller.samples": 0})
    for key in ("controller.sample", "nosection.x", "nokey"):
        with pytest.raises(ConfigFileError, match=rf"^{key}=1: unknown setting$"):
            cfg.merged({key: 1})


def test_vehicle_thrust_range() -> None:
    RuntimeConfig().merged({"mission.thrust": 1500.0}).check_vehicle(builtin("remus100").actuators)  # rpm
    with pytest.raises(ConfigFileError, match=r"mission\.thrust=40\.0: .*\[-30, 30\] N \(vehicle micro_auv\)"):
        RuntimeConfig().merged({"mission.thrust": 40.0}).check_vehicle(builtin("micro_auv").actuators)


def test_weights_must_fit_the_variant() -> None:
    cfg = RuntimeConfig().merged({"controller.q_s": [1.0] * 6})
    assert cfg.controller.weights("attitude", MICRO_LIMITS).q_s == (1.0,) * 6
    with pytest.raises(ConfigFileError, match=r"^controller\.q_s=.*6 weights, the 6dof model's state has 12$"):
        cfg.controller.weights("6dof", MICRO_LIMITS)


BAD_FILES = [
    ("[controler]\nsamples = 5\n", r"\[controler\]: unknown section \(known: link, model"),
    ("[controller]\nsample = 5\n", r"controller\.sample=5: unknown key in \[controller\] \(known: kind, samples"),
    ("colour = 'red'\n", r'colour="red": unknown key'),
    ("controller = 5\n", r"controller=5: expected a table \[controller\]"),
    ("[controller]\nsamples = 0\n", r"controller\.samples=0: expected an integer in \[2, 100000\]$"),
    ("[controller]\nsamples = 1000.0\n", r"controller\.samples=1000\.0: expected an integer"),
    ("[controller]\nsamples = '1000'\n", r'controller\.samples="1000": expected an integer'),
    ("[controller]\nsamples = true\n", r"controller\.samples=true: expected an integer"),
    ("[controller]\ntemperature = 0\n", r"controller\.temperature=0: expected a finite number in \(0, 1e\+06\]"),
    ("[controller]\ntemperature = nan\n", r"controller\.temperature=nan: expected a finite number"),
    ("[controller]\nkind = 'lqr'\n", r'controller\.kind="lqr": expected one of "mppi", "pid"'),
    ("[controller]\nq_a = [0, 1]\n", r"controller\.q_a=\[0, 1\]: expected a list of 3 finite numbers >= 0"),
    ("[controller]\nq_s = [1, 1, 1, 1, 1, -1]\n", r"controller\.q_s=\[1, 1, 1, 1, 1, -1\]: expected a list of 6 or 12"),
    ("[link]\nbaud = 300\n", r"link\.baud=300: expected an integer in \[1200, 4000000\]"),
    ("[link]\nport = ''\n", r'link\.port="": expected a serial device'),
    ("[model]\nproviders = 'CPUExecutionProvider'\n", r"model\.providers=.*: expected a non-empty list of"),
    ("[model]\nproviders = []\n", r"model\.providers=\[\]: expected a non-empty list"),
    ("[model]\nvariant = '3dof'\n", r'model\.variant="3dof": expected one of "6dof", "attitude"'),
    ("[mission]\nname = 'figure8'\n", r'mission\.name="figure8": expected zigzag, helix, steps, sysid, gcs or a '
     r'mission file'),
    ("[controller]\nantithetic = 1\n", r"controller\.antithetic=1: expected true or false"),
    ("[controller]\nnoise_scales = [1.0, 0.0]\n",
     r"controller\.noise_scales=\[1\.0, 0\.0\]: expected a list of 1 to 16 numbers in \(0, 10\]"),
    ("[controller]\ndisturbance = \"on\"\n", r'controller\.disturbance="on": expected one of "observer", "off"'),
    ("[controller]\ndisturbance_time_constant_s = 0.0\n",
     r"controller\.disturbance_time_constant_s=0\.0: expected a finite number in \[0\.1, 3600\]"),
    ("[controller]\naction_reference = \"trim!\"\n", r'controller\.action_reference="trim!": expected one of'),
    ("[controller]\nnoise_smoothing = 1.0\n",
     r"controller\.noise_smoothing=1\.0: expected a finite number in \[0, 0\.99\]"),
    ("[mission]\nduration_s = -1\n", r"mission\.duration_s=-1: expected a finite number in \(0, 86400\]"),
    ("[logs]\nkeep = 1001\n", r"logs\.keep=1001: expected an integer in \[0, 1000\]"),
    ("[logs]\nmax_bytes = 10\n", r"logs\.max_bytes=10: expected an integer in \[4096, "),
    ("[gcs]\nurl = 'tcp:1.2.3.4:5760'\n", r'gcs\.url="tcp:1\.2\.3\.4:5760": expected "udpin:ADDRESS:PORT"'),
    ("[gcs]\nurl = 'udpin:0.0.0.0:70000'\n", r'gcs\.url="udpin:0\.0\.0\.0:70000": expected'),
    ("[gcs]\non_gcs_lost = 'land'\n", r'gcs\.on_gcs_lost="land": expected one of "hold", "end"'),
    ("[gcs]\nsystem_id = 0\n", r"gcs\.system_id=0: expected an integer in \[1, 255\]"),
    ("[status]\nmax_overrun_fraction = 2\n", r"status\.max_overrun_fraction=2: expected a finite number in \[0, 1\]"),
    ("[status]\nevery_s = {a = 1}\n", r"status\.every_s=\{a = 1\}: expected a finite number"),
    ("[controller\nsamples = 5\n", r"not valid TOML \(.*line 1"),
    ("[controller]\nsamples = 5\nsamples = 6\n", r"not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD_FILES)
def test_bad_files_are_refused_in_one_line_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    p = write(tmp_path, text)
    with pytest.raises(ConfigFileError) as info:
        load_config(p)
    text_of = str(info.value)
    assert "\n" not in text_of
    assert text_of.startswith(f"{p}: ")
    assert re.search(message, text_of), text_of


def test_files_that_cannot_be_read(tmp_path: Path) -> None:
    with pytest.raises(ConfigFileError, match=r"missing\.toml: no such configuration file$"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigFileError, match="is a folder"):
        load_config(tmp_path)
    (tmp_path / "latin1.toml").write_bytes(b"vehicle = '\xe9'\n")
    with pytest.raises(ConfigFileError, match="not UTF-8"):
        load_config(tmp_path / "latin1.toml")


def test_built_directly_it_is_validated_too() -> None:
    from runtime.config import ControllerSettings

    with pytest.raises(ConfigFileError, match=r"^controller\.seed=-1: "):
        ControllerSettings(seed=-1)
    with pytest.raises(ConfigFileError, match=r"^link=5: expected a table \[link\]$"):
        RuntimeConfig(link=5)  # type: ignore[arg-type]
