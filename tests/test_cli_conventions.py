"""Every console script follows the one command-line convention (runtime/core/cli.py, README "Command-line
conventions"): its parser is a OneLineParser with a whole-sentence description, every option has help text and
shows its default, numbers are parsed by the bounded `int_arg` / `float_arg` (so NaN, inf and out-of-range
values are refused up front), and option names come from the agreed set."""

from __future__ import annotations

import argparse
import configparser
import importlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from runtime.core.cli import OneLineParser, float_arg, int_arg

ROOT = Path(__file__).resolve().parents[1]
# names the convention replaced: what each is called now
RETIRED = {"--plots": "--out-dir", "--json": "--out", "--threads": "--torch-threads or --ort-threads",
           "--command-log": "--log", "--data": "a positional input", "--checkpoint": "a positional input",
           "--model": "a positional input", "--output": "--out", "--outdir": "--out-dir"}  # fmt: skip


def console_scripts() -> dict[str, str]:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    lines = [line.strip() for line in cfg["options.entry_points"]["console_scripts"].splitlines() if line.strip()]
    return dict(tuple(part.strip() for part in line.split("=", 1)) for line in lines)  # type: ignore[misc]


class _Caught(Exception):
    """Raised in place of parse_args, carrying the parser."""


def parser_of(target: str, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The parser a console script builds, caught at its parse_args call (the tool does no work)."""
    module, func = target.split(":")
    main: Callable[[list[str]], int] = getattr(importlib.import_module(module), func)

    def catch(self: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
        raise _Caught(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", catch)
    with pytest.raises(_Caught) as caught:
        main([])
    return caught.value.args[0]


ALL_SCRIPTS = console_scripts()
SCRIPTS = {name: target for name, target in ALL_SCRIPTS.items() if name != "auv"}  # the tools; `auv` runs them


def test_every_tool_is_a_console_script_with_the_auv_prefix() -> None:
    assert len(SCRIPTS) >= 15 and all(name.startswith("auv-") for name in SCRIPTS)
    assert ALL_SCRIPTS["auv"] == "tools.auv:main"


def test_auv_runs_every_tool_as_a_subcommand_in_the_workflows_order(capsys: pytest.CaptureFixture[str]) -> None:
    """Every auv-* console script is one `auv` subcommand (same module and function, the torch tools' behind
    tools.launch's guard), and nothing else is; `auv --help` lists the workflow first, in its order."""
    from tools import auv, launch

    entries = [*auv.WORKFLOW, *(e for _, (_, group) in auv.GROUPS.items() for e in group)]
    guarded = {f"tools.launch:{name}": target for name, (_, target) in launch.GUARDED.items()}
    assert sorted(alias for _, alias, _, _ in entries) == sorted(SCRIPTS)
    for _, alias, target, line in entries:
        assert guarded.get(SCRIPTS[alias], SCRIPTS[alias]) == target, alias
        assert line and len(line) < 70
    assert auv.main(["--help"]) == 0
    text = capsys.readouterr().out
    order = [text.index(f"  {name} ") for name in ("datagen", "import", "train", "eval", "export", "board",
                                                  "runtime", "fly")]  # fmt: skip
    assert order == sorted(order) and "  bench link " in text and "  study ablation " in text
    assert auv.main(["bench", "--help"]) == 0 and "  link " in capsys.readouterr().out  # a group lists its own
    for argv, message in ((["nope"], "auv: error: 'nope' is not a subcommand: expected one of vehicle, datagen"),
                          (["bench"], "auv: error: auv bench nothing: expected one of datagen"),
                          ([], "auv: error: a subcommand is needed")):  # fmt: skip
        assert auv.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and err.count("\n") == 1, err
    # a subcommand is the tool: its options, its errors, its exit status
    run = subprocess.run([sys.executable, "-m", "tools.auv", "datagen", "--profile", "nope", "--out", "x.npz"],
                         capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and run.stderr.startswith("auv-datagen: error: --profile invalid choice"), run.stderr


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_parser_follows_the_convention(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    parser = parser_of(SCRIPTS[name], monkeypatch)
    assert isinstance(parser, OneLineParser), f"{name}: not a OneLineParser"
    assert parser.prog == name
    description = (parser.description or "").strip()
    assert description.endswith((".", ")")), f"{name}: description cut mid-sentence: {description[-60:]!r}"
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        label = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip(), f"{name} {label}: no help text"
        for option in action.option_strings:
            assert option not in RETIRED, f"{name} {option}: the convention calls it {RETIRED[option]}"
        shown = formatter._expand_help(action) if action.option_strings else action.help
        has_default = not (action.default is None or action.default is False or action.default == argparse.SUPPRESS)
        if action.option_strings and has_default:
            assert "default" in shown.lower(), f"{name} {label}: default {action.default!r} not shown"
        assert action.type not in (int, float), f"{name} {label}: a bare {action.type.__name__}; use int_arg/float_arg"
        if "--out" in action.option_strings:
            assert "folder" not in action.help.lower(), f"{name} --out names a file; a folder is --out-dir"
        if "--out-dir" in action.option_strings:
            assert "folder" in action.help.lower(), f"{name} --out-dir: help should say it is a folder"


def test_bounded_number_types_name_the_option_and_value(capsys: pytest.CaptureFixture[str]) -> None:
    parser = OneLineParser(prog="tool", description="A tool.")
    parser.add_argument("--seed", type=int_arg(0), default=0, help="seed")
    parser.add_argument("--speed", type=float_arg(0.0, 100.0, lo_open=True), default=1.0, help="speed")
    for argv, message in ((["--seed", "-1"], "--seed -1: expected an integer >= 0"),
                          (["--seed", "x"], "--seed x: expected an integer >= 0"),
                          (["--speed", "nan"], "--speed nan: expected a finite number in (0, 100]"),
                          (["--speed", "inf"], "--speed inf"), (["--speed", "0"], "--speed 0"),
                          (["--speed", "1e6"], "--speed 1e6")):  # fmt: skip
        with pytest.raises(SystemExit) as exit_:
            parser.parse_args(argv)
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and message in err and err.count("\n") == 1, err
    assert parser.parse_args(["--speed", "100", "--seed", "3"]).speed == 100.0
    assert "(default: 0)" in parser.format_help()


def test_ctrl_c_while_torch_loads_is_one_line_and_exit_130(tmp_path: Path) -> None:
    """The torch tools' console scripts import their module inside a Ctrl-C guard (tools.launch): a Ctrl-C in the
    seconds torch takes to load ends as a Ctrl-C later in the run does. A module that sleeps at import stands in
    for torch, so that the Ctrl-C lands inside the import whatever the machine's speed."""
    assert SCRIPTS["auv-export"] == "tools.launch:export" and SCRIPTS["auv-train"] == "tools.launch:train"
    # a shell in the background starts its children with SIGINT ignored; a terminal's foreground job gets it
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from tools.launch import launch; sys.exit(launch('auv-export', 'tests.slow_import:main'))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    time.sleep(2.0)  # python started; the import sleeps for a minute
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err == "auv-export: interrupted while starting; nothing was done\n" and out == ""
