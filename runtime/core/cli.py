"""Command-line conventions shared by every console entry point (numpy-free, so the vehicle's tools use it too).

The convention (README, "Command-line conventions"):
- inputs are positional; `--out FILE` names a tool's one output file, `--out-dir DIR` its folder of outputs,
  `--log FILE` a log written as the tool runs;
- every option has help text and shows its default (`OneLineParser` appends "(default: X)" where the help text
  does not already say it);
- a bad value is refused before any work, in one line naming the option and the value, with exit status 2
  (`int_arg`, `float_arg`, `choice_list`), and so is any other bad input (`run_main`);
- Ctrl-C prints one line and exits 130;
- outputs are written beside their target and renamed into place only when complete (`atomic_output`,
  `StagedDir`), so a failed run never replaces a good output and leaves no temporary file behind.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import NoReturn, TextIO, TypeVar

T = TypeVar("T")

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class OutputError(ValueError):
    """An output path that cannot be written (a folder where a file is wanted, a parent that is a file, …)."""


class _DefaultsFormatter(argparse.HelpFormatter):
    """Shows every option's default, unless its help text already speaks of one."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        no_default = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "default" in text.lower() or no_default or not action.option_strings:
            return text
        default = action.default
        if isinstance(default, list | tuple):
            default = " ".join(str(v) for v in default)
        return f"{text} (default: {str(default).replace('%', '%%')})"


class OneLineParser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line, `prog: error: --option value: what was expected`, exit code 2;
    its help shows every default."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", _DefaultsFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]

    def error(self, message: str) -> NoReturn:
        # argparse says "argument --seed: -1: expected …"; the convention is "--seed -1: expected …"
        message = re.sub(r"^argument ([^:]*?)(?:/[^:]*)?: ", r"\1 ", message)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def first_paragraph(doc: str | None) -> str:
    """A module docstring's first paragraph as one line: a parser's description, never cut mid-sentence."""
    return " ".join((doc or "").strip().split("\n\n")[0].split())


def _num(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"


def _bounds_text(kind: str, lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"expected {kind} in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}]"
    if lo is not None:
        return f"expected {kind} {'>' if lo_open else '>='} {_num(lo)}"
    if hi is not None:
        return f"expected {kind} <= {_num(hi)}"
    return f"expected {kind}"


def int_arg(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """argparse `type=` for an integer within [lo, hi] (either bound optional)."""
    expected = _bounds_text("an integer", lo, hi, False)

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text}: {expected}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text}: {expected}")
        return value

    parse.__name__ = "integer"
    return parse


def float_arg(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> Callable[[str], float]:
    """argparse `type=` for a finite number within [lo, hi] ((lo, hi] with lo_open); NaN and inf are refused."""
    expected = _bounds_text("a finite number", lo, hi, lo_open)

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text}: {expected}") from None
        bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
        if not math.isfinite(value) or bad_lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text}: {expected}")
        return value

    parse.__name__ = "number"
    return parse


def floats_arg(lo: float, hi: float, *, lo_open: bool = False, most: int = 16) -> Callable[[str], tuple[float, ...]]:
    """argparse `type=` for 1 to `most` comma-separated finite numbers, each within [lo, hi] ((lo, hi] with
    lo_open)."""
    one = float_arg(lo, hi, lo_open=lo_open)
    expected = _bounds_text(f"1 to {most} comma-separated numbers, each", lo, hi, lo_open)

    def parse(text: str) -> tuple[float, ...]:
        parts = [p.strip() for p in text.split(",")]
        try:
            values = tuple(one(p) for p in parts)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"{text}: {expected}") from None
        if not 1 <= len(values) <= most:
            raise argparse.ArgumentTypeError(f"{text}: {expected}")
        return values

    parse.__name__ = "numbers"
    return parse


def fail(prog: str, exc: BaseException) -> int:
    """Print an exception as one line on stderr and return the exit code 2, for `return fail(...)` in main()."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    print(f"{prog}: error: {text}", file=sys.stderr)
    return EXIT_BAD_INPUT


def run_main(prog: str, body: Callable[[], int], errors: tuple[type[BaseException], ...] = (ValueError, OSError),
             on_interrupt: Callable[[], str | None] | None = None) -> int:  # fmt: skip
    """Run a CLI's body: an error of `errors` becomes one line and exit 2, Ctrl-C one line and exit 130
    (`on_interrupt` may add what was kept, e.g. a resumable checkpoint's path)."""
    try:
        return body()
    except KeyboardInterrupt:
        extra = on_interrupt() if on_interrupt else None
        print(f"{prog}: interrupted" + (f"; {extra}" if extra else ""), file=sys.stderr)
        return EXIT_INTERRUPTED
    except errors as exc:
        return fail(prog, exc)


def check_output_file(path: str | os.PathLike[str], option: str = "--out",
                      inputs: Sequence[str | os.PathLike[str] | None] = ()) -> Path:  # fmt: skip
    """Refuse, before any work, an output file path that cannot be written: an existing folder, a parent that is
    a file, or one of the tool's `inputs` (a successful run would destroy it). Creates the parent folders."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{option} {p}: is a folder; expected a file path")
    for given in inputs:
        if given is not None and _same_file(p, Path(given)):
            raise OutputError(f"{option} {p}: is an input of this run ({given}); name another file")
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise OutputError(f"{option} {p}: {parent} is not a folder")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{option} {p}: cannot create its folder ({exc.strerror or exc})") from None
    if not os.access(p.parent, os.W_OK):
        raise OutputError(f"{option} {p}: folder {p.parent} is not writable")
    return p


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def open_output(path: str | os.PathLike[str], option: str, opener: Callable[[Path], T]) -> T:
    """opener(path) for an output file checked by `check_output_file`; an OSError becomes an OutputError naming the
    option and the file (not a bare "[Errno 2] ...")."""
    p = check_output_file(path, option)
    try:
        return opener(p)
    except OSError as exc:
        raise OutputError(f"{option} {p}: cannot open ({exc.strerror or exc})") from None


def check_output_dir(path: str | os.PathLike[str], option: str = "--out-dir") -> Path:
    """Refuse, before any work, an output folder that is a file or cannot be created; creates it."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option} {p}: is a file; expected a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{option} {p}: cannot create it ({exc.strerror or exc})") from None
    if not os.access(p, os.W_OK):
        raise OutputError(f"{option} {p}: is not writable")
    return p


def temp_path(target: Path) -> Path:
    """A hidden temporary file beside `target`, with its suffix kept (numpy and onnx look at it)."""
    return target.with_name(f".{target.stem}.tmp{os.getpid()}{target.suffix}")


@contextlib.contextmanager
def atomic_output(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside `target`; when the block completes, rename it onto `target`; when it raises
    (or is interrupted), remove it, leaving `target` as it was."""
    final = Path(target)
    tmp = temp_path(final)
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


class StagedDir:
    """A set of outputs staged in a hidden folder beside the output folder and moved in together by `commit()`;
    `discard()` (or leaving the `with` block by an exception) removes them, the output folder untouched."""

    def __init__(self, out_dir: str | os.PathLike[str]) -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir.parent / f".{self.out_dir.name}.tmp{os.getpid()}"
        shutil.rmtree(self.path, ignore_errors=True)
        self.path.mkdir(parents=True)

    def __enter__(self) -> StagedDir:
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()

    def commit(self, names: Sequence[str] | None = None) -> list[Path]:
        """Move the staged files (all, or `names`) into the output folder, each by one rename."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        moved = []
        for name in names if names is not None else sorted(p.name for p in self.path.iterdir()):
            os.replace(self.path / name, self.out_dir / name)
            moved.append(self.out_dir / name)
        self.discard()
        return moved

    def keep_as(self, folder: str | os.PathLike[str]) -> Path:
        """Move the staged files to `folder` (replacing it) instead of the output folder, e.g. a failed run's logs."""
        dest = Path(folder)
        shutil.rmtree(dest, ignore_errors=True)
        os.replace(self.path, dest)
        return dest

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


class Progress:
    """Progress of long work that reads well in a terminal and in a pipe: a bar redrawn in place on a tty, a line
    every `every_s` seconds otherwise (and at the end)."""

    def __init__(self, prog: str, total: float, unit: str = "", every_s: float = 5.0,
                 stream: TextIO | None = None, enabled: bool = True) -> None:  # fmt: skip
        self.prog, self.total, self.unit, self.every_s = prog, max(float(total), 1e-12), unit, every_s
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.enabled = enabled
        self.t0 = self._last = time.monotonic()
        self.done = 0.0

    def update(self, done: float, note: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        now = time.monotonic()
        final = done >= self.total
        if not self.tty and not final and now - self._last < self.every_s:
            return
        self._last = now
        frac = min(done / self.total, 1.0)
        elapsed = now - self.t0
        eta = f", {elapsed * (1 - frac) / frac:.0f} s left" if 0 < frac < 1 else ""
        text = f"{self.prog}: {100 * frac:5.1f}% ({done:g}/{self.total:g} {self.unit}, {elapsed:.0f} s{eta})"
        text += f" {note}" if note else ""
        if self.tty:
            bar = "#" * int(20 * frac)
            self.stream.write(f"\r[{bar:<20}] {text}\x1b[K" + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self.done < self.total:
            self.stream.write("\n")
            self.stream.flush()
