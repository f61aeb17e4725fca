"""runtime.config: the daemon's configuration file — one-line errors naming the key, overrides, print/reload."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path
from typing import Any

import pytest

from runtime.config import (
    ConfigFileError,
    ControllerKind,
    GcsLostAction,
    RuntimeConfig,
    Setting,
    argv_of,
    default_weights,
    load_config,
    overrides_of,
    settings,
    to_toml,
)
from runtime.core.vehicle import builtin
from runtime.daemon import build_parser, settings_of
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


# --- the settings table: the file, the command line and --print-config from one declaration ---------------------


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {(a.option_strings[0] if a.option_strings else a.dest): a for a in parser._actions}


def test_every_option_of_auv_runtime_is_a_setting_of_the_table_and_back() -> None:
    table = {s.option: s for s in settings() if s.option}
    own = {"-h", "--config", "--print-config"}
    actions = _options(build_parser())
    assert set(actions) - own == {s.option if s.option.startswith("-") else s.dest for s in table.values()}
    for s in table.values():
        a = actions[s.option if s.option.startswith("-") else s.dest]
        assert a.dest == s.dest and a.default is None, s.key  # not given: the file's value stands
        assert s.key in a.help and s.doc in a.help, s.key
        if s.default is not None:
            assert f"(default: {s.to_text(s.default)})" in a.help, s.key
    # and every key of the file is a setting of the table, in the printed file as in the table
    printed = to_toml(RuntimeConfig())
    section = ""
    seen = []
    for line in printed.splitlines():
        if line.startswith("["):
            section = line.strip("[]") + "."
        elif m := re.match(r"^(?:# )?(\w+)(?: = |: not set)", line):
            seen.append(section + m.group(1))
    assert seen == [s.key for s in settings()]


def _bounds(s: Setting) -> tuple[float, float, bool] | None:
    c = s.check
    if hasattr(c, "lo") and hasattr(c, "hi"):
        return c.lo, c.hi, getattr(c, "lo_open", False)
    return None


@pytest.mark.parametrize("s", [s for s in settings() if s.option], ids=lambda s: s.key)
def test_each_option_takes_what_the_file_takes_and_refuses_what_it_refuses(s: Setting, capsys: Any) -> None:
    """Bounds included: the option's first value in and just outside the setting's range give the file's answer."""
    parser = build_parser()
    opt = [s.option] if s.option.startswith("-") else []

    def parse(text: str) -> Any:
        return settings_of(parser.parse_args([*opt, text]))

    bounds = _bounds(s)
    if bounds is not None:
        lo, hi, lo_open = bounds
        is_int = isinstance(s.default, int) and not isinstance(s.default, bool)
        inside = [hi] if lo_open else [lo, hi]
        step = 1 if is_int else max(abs(hi), 1.0) * 1e-6
        outside = [hi + step] + ([lo] if lo_open else [lo - step])
        for v in inside:
            cfg = parse(str(v))
            assert cfg == RuntimeConfig().merged({s.key: v}), (s.key, v)
        for v in outside:
            with pytest.raises(ConfigFileError):
                RuntimeConfig().merged({s.key: v})
            with pytest.raises(SystemExit) as exc:
                parse(str(v))
            assert exc.value.code == 2
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and (s.option in err or s.dest in err), err
    elif s.choices is not None:
        for word in s.choices:
            assert parse(word) == RuntimeConfig().merged({s.key: s.from_text(word)})
        with pytest.raises(SystemExit):
            parse("no-such-choice")
        capsys.readouterr()
    # the option's text of the default gives the default (argv_of and the help show this text)
    if s.default is not None and s.option.startswith("-"):
        assert parse(s.to_text(s.default)) == RuntimeConfig(), s.key
        assert argv_of({s.key: s.default}) == [s.option, s.to_text(s.default)]


def test_the_closed_loop_passes_the_runtime_its_own_settings() -> None:
    from tools import closed_loop

    args = closed_loop.build_parser().parse_args(["m.onnx", "--samples", "250", "--sampling", "plain",
                                                  "--disturbance-tau", "15", "--providers", "A,B"])  # fmt: skip
    given = overrides_of(args, closed_loop.PASSED)
    assert given == {"controller.samples": 250, "controller.antithetic": False,
                     "controller.disturbance_time_constant_s": 15.0, "model.providers": ("A", "B")}  # fmt: skip
    runtime = settings_of(build_parser().parse_args(["m.onnx", *argv_of(given)]))
    assert runtime == RuntimeConfig().merged({"model.path": "m.onnx", **given})
    assert closed_loop.passed_settings(args).controller.samples == 250
    table = {s.key: s for s in settings()}
    loop = _options(closed_loop.build_parser())
    for key in closed_loop.PASSED:
        assert loop[table[key].option].dest == table[key].dest and loop[table[key].option].default is None
    with pytest.raises(SystemExit):  # the same bound as auv-runtime's
        closed_loop.build_parser().parse_args(["m.onnx", "--ort-threads", "65"])
