"""The README and docs/ in step with the code: every `auv-*` command they show names a console script of setup.cfg
and only options its parser has; the README stays short; the pages describe the project as it is.

Commands are the lines of fenced code blocks (continued with a trailing backslash, split at `&&`, `||`, `;`, `|`,
comments after `#` dropped) and inline code spans that start with a console script's name. A tool's options are
read from its own `--help` (its module's `main(["--help"])`), so nothing runs.
"""

from __future__ import annotations

import configparser
import importlib
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = [README, *sorted(DOCS.rglob("*.md"))]
MAX_README_LINES = 250
# wording that leans on context a reader does not have: the project's history, machines and threads they cannot see
HISTORY = re.compile(r"the prototype|reference machine|earlier session|first (dataset )?version|\bv1\b|the issue'?s? ",
                     re.IGNORECASE)  # fmt: skip

FENCE = re.compile(r"^\s*(```|~~~)\s*(\w*)")
CODE_SPAN = re.compile(r"`([^`]+)`")
COMMAND = re.compile(r"^(auv-[a-z0-9-]*[a-z0-9])(?:\s|$)")
OPTION = re.compile(r"(?<![\w-])--[a-z0-9][a-z0-9-]*")
SEPARATORS = re.compile(r"&&|\|\||;|\|")
COMMENT = re.compile(r"(^|\s)#.*$")
NOT_SHELL = {"python", "py", "toml", "ini", "json"}


def _setup_cfg() -> configparser.ConfigParser:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg", encoding="utf-8")
    return cfg


def console_scripts() -> dict[str, str]:
    """Console script name -> "module:function", from setup.cfg [options.entry_points]."""
    scripts = {}
    for line in _setup_cfg()["options.entry_points"]["console_scripts"].strip().splitlines():
        name, _, target = line.partition("=")
        scripts[name.strip()] = target.strip()
    return scripts


SCRIPTS = {name: target for name, target in console_scripts().items() if name != "auv"}  # auv: their subcommands
DISTRIBUTION = _setup_cfg()["metadata"]["name"]


def _shell_commands(text: str) -> Iterator[str]:
    for segment in SEPARATORS.split(COMMENT.sub("", text)):
        yield segment.strip()


def commands(page: Path) -> Iterator[tuple[int, str]]:
    """(line number, command text) of every command-like text on a page: fenced shell lines and inline code."""
    lines = page.read_text(encoding="utf-8").splitlines()
    fence, lang, pending, pending_no = None, "", "", 0
    prose: list[tuple[int, str]] = []

    def spans(block: list[tuple[int, str]]) -> Iterator[tuple[int, str]]:
        # a paragraph at a time: a code span may wrap onto the next line
        text = "\n".join(line for _, line in block)
        for m in CODE_SPAN.finditer(text):
            yield block[0][0] + text.count("\n", 0, m.start()), " ".join(m.group(1).split())

    for no, line in enumerate(lines, 1):
        m = FENCE.match(line)
        if m and (fence is None or m.group(1) == fence):
            if fence is None:
                yield from spans(prose)
                prose = []
                fence, lang = m.group(1), m.group(2).lower()
            else:
                fence = None
            continue
        if fence is None:
            if line.strip():
                prose.append((no, line))
            else:
                yield from spans(prose)
                prose = []
            continue
        if lang in NOT_SHELL:
            continue
        if not pending:
            pending_no = no
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        for command in _shell_commands(pending + line):
            yield pending_no, command
        pending = ""
    yield from spans(prose)


def documented() -> list[tuple[str, str, int, list[str]]]:
    """(tool, page, line, options) of every `auv-*` command the pages show."""
    found = []
    for page in PAGES:
        where = str(page.relative_to(ROOT))
        for no, text in commands(page):
            m = COMMAND.match(text)
            if m and m.group(1) != DISTRIBUTION:
                found.append((m.group(1), where, no, OPTION.findall(text[m.end(1) :])))
    return found


DOCUMENTED = documented()


def help_options(tool: str, capsys: pytest.CaptureFixture[str]) -> set[str]:
    """The long options of a console script, from the option column of its `--help`."""
    module, _, func = SCRIPTS[tool].partition(":")
    main = getattr(importlib.import_module(module), func)
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code in (0, None), f"{tool} --help exited with {exit_info.value.code}"
    text = capsys.readouterr().out
    options: set[str] = set()
    for line in text.splitlines():
        if re.match(r"^ {2,4}-", line):  # an argument's invocation column, e.g. "  -o, --out-dir DIR   help…"
            options.update(OPTION.findall(re.split(r"\s{2,}", line.strip())[0]))
    assert "--help" in options, f"{tool} --help: no option column found in\n{text}"
    return options


def test_readme_is_short() -> None:
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; keep it at most {MAX_README_LINES}, details in docs/"


def test_readme_and_docs_describe_the_present() -> None:
    hits = [f"{path.relative_to(ROOT)}:{no}: {m.group(0)!r}"
            for path in [README, *sorted(p for p in DOCS.rglob("*") if p.is_file())]
            for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
            for m in HISTORY.finditer(line)]  # fmt: skip
    assert not hits, "wording that needs context a reader does not have:\n" + "\n".join(hits)


def test_relative_links_resolve() -> None:
    broken = []
    for page in PAGES:
        for no, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            for target in re.findall(r"\]\(([^)\s]+)\)", line):
                path = target.split("#", 1)[0]
                if path and not re.match(r"^[a-z]+:", path) and not (page.parent / path).exists():
                    broken.append(f"{page.relative_to(ROOT)}:{no}: {target}")
    assert not broken, "links to files that do not exist:\n" + "\n".join(broken)


def test_the_workflow_is_shown_and_found() -> None:
    """The README shows the pipeline's commands (and the extraction above finds them)."""
    shown = {tool for tool, page, _, _ in DOCUMENTED if page == "README.md"}
    assert {"auv-datagen", "auv-train", "auv-eval", "auv-export", "auv-closed-loop"} <= shown


def test_commands_name_console_scripts() -> None:
    unknown = sorted(f"{tool} ({page}:{no})" for tool, page, no, _ in DOCUMENTED if tool not in SCRIPTS)
    assert not unknown, "commands that are no console script of setup.cfg: " + ", ".join(unknown)


@pytest.mark.parametrize("tool", sorted({t for t, _, _, _ in DOCUMENTED if t in SCRIPTS}))
def test_documented_options_exist(tool: str, capsys: pytest.CaptureFixture[str]) -> None:
    options = help_options(tool, capsys)
    missing = sorted({(opt, page, no) for t, page, no, opts in DOCUMENTED if t == tool for opt in opts
                      if opt not in options})  # fmt: skip
    assert not missing, f"options the docs show that `{tool} --help` does not list: " + "; ".join(
        f"{opt} ({page}:{no})" for opt, page, no in missing
    )


def test_options_named_in_prose_exist(capsys: pytest.CaptureFixture[str]) -> None:
    """An option named on its own in inline code (`--out-dir DIR`) is one some `auv-*` tool has."""
    known: set[str] = set()
    for tool in SCRIPTS:
        known |= help_options(tool, capsys)
    unknown = sorted(
        f"{opt} ({page.relative_to(ROOT)}:{no})"
        for page in PAGES
        for no, text in commands(page)
        if text.startswith("--")
        for opt in OPTION.findall(text)
        if opt not in known
    )
    assert not unknown, "options no console script has: " + ", ".join(unknown)
