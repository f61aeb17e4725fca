"""deploy/: the systemd unit (systemd-analyze verify where available, and its keys), the udev rule, the example
configuration."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.config import load_config
from tests.vehicles import MICRO_LIMITS

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNIT = DEPLOY / "auv-runtime.service"
RULES = DEPLOY / "99-auv-board.rules"
VENV_EXE = "/opt/auv-pinn/.venv/bin/auv-runtime"


def unit_sections(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd's unit syntax: [Section] headers, Key=value lines (keys may repeat), # and ; comments."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for no, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        m = re.fullmatch(r"\[(\w+)\]", line)
        if m:
            current = sections.setdefault(m.group(1), {})
            continue
        key, sep, value = line.partition("=")
        assert sep and current is not None and re.fullmatch(r"[A-Za-z]+", key), f"{UNIT.name}:{no}: {line!r}"
        current.setdefault(key, []).append(value)
    return sections


def test_the_unit_runs_the_daemon_as_a_service() -> None:
    s = unit_sections(UNIT.read_text(encoding="utf-8"))
    assert set(s) == {"Unit", "Service", "Install"}
    svc = {k: v[-1] for k, v in s["Service"].items()}
    assert svc["Type"] == "simple"
    assert svc["ExecStart"] == f"{VENV_EXE} --config /etc/auv-runtime/runtime.toml"
    assert svc["Restart"] == "on-failure" and float(svc["RestartSec"]) > 0
    assert svc["User"] == "auv" and "dialout" in svc["SupplementaryGroups"].split()
    assert svc["KillSignal"] == "SIGTERM" and 5 <= float(svc["TimeoutStopSec"]) <= 60
    assert svc["RestartPreventExitStatus"] == "2"  # a bad configuration is not retried
    assert svc["NoNewPrivileges"] == "yes" and svc["ProtectSystem"] == "strict" and svc["CapabilityBoundingSet"] == ""
    # hardening that would hide the serial adapter (and the Jetson's GPU) is left out
    for key in ("PrivateDevices", "DevicePolicy", "DeviceAllow", "MemoryDenyWriteExecute"):
        assert key not in svc
    assert s["Install"]["WantedBy"] == ["multi-user.target"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    # verify checks that ExecStart's program exists: point it at this checkout's auv-runtime
    exe = Path(sys.executable).with_name("auv-runtime")
    if not exe.exists():
        pytest.skip("auv-runtime console script not installed in this environment")
    unit = tmp_path / UNIT.name
    unit.write_text(UNIT.read_text(encoding="utf-8").replace(VENV_EXE, str(exe)), encoding="utf-8")
    done = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in (done.stdout + done.stderr).splitlines() if UNIT.name in line]
    assert done.returncode == 0 and not complaints, done.stdout + done.stderr


def test_the_udev_rule_names_the_board_for_dialout() -> None:
    rules = [line for line in RULES.read_text(encoding="utf-8").splitlines() if line.strip() and
             not line.lstrip().startswith("#")]  # fmt: skip
    assert len(rules) == 2
    vendors = set()
    for rule in rules:
        pairs = dict(re.findall(r'(\w+(?:\{\w+\})?)\s*(?:==|\+?=)\s*"([^"]*)"', rule))
        assert pairs["SUBSYSTEM"] == "tty"
        assert re.fullmatch(r"[0-9a-f]{4}", pairs["ATTRS{idVendor}"])
        assert re.fullmatch(r"[0-9a-f]{4}", pairs["ATTRS{idProduct}"]) and pairs["ATTRS{serial}"]
        assert (pairs["SYMLINK"], pairs["GROUP"], pairs["MODE"]) == ("auv-board", "dialout", "0660")
        assert 'SYMLINK+="auv-board"' in rule and 'TAG+="systemd"' in rule
        assert rule.count('"') % 2 == 0 and "\\" not in rule  # one line each, quotes balanced
        vendors.add(pairs["ATTRS{idVendor}"])
    assert vendors == {"0403", "10c4"}  # FTDI and Silicon Labs CP210x


def test_the_example_configuration_is_what_the_unit_reads() -> None:
    cfg = load_config(DEPLOY / "runtime.example.toml")
    assert cfg.link.port == "/dev/auv-board"  # the udev rule's name
    assert cfg.logs.tlog is not None and cfg.logs.tlog.startswith("/var/log/auv-runtime/")  # the unit's LogsDirectory
    assert cfg.logs.step_csv is not None and cfg.logs.step_csv.startswith("/var/log/auv-runtime/")


def test_the_k100_configuration_loads_as_documented() -> None:
    """deploy/runtime.k100.toml: the tenth-of-the-compute MPPI settings of docs/closed_loop.md."""
    c = load_config(DEPLOY / "runtime.k100.toml").controller
    assert (c.samples, c.temperature, c.antithetic, c.noise_elevator_deg, c.noise_rudder_deg) == (100, 0.5, True,
                                                                                                  3.0, 3.0)  # fmt: skip
    cfg = c.mppi_config(MICRO_LIMITS)
    assert cfg.samples == 100 and cfg.noise_std[1:] == pytest.approx((math.radians(3.0), math.radians(3.0)))
