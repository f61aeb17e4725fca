"""Command-line conventions shared by every console entry point: a one-line error and exit code 2."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


class OneLineParser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line, `prog: error: message`, with exit code 2 (`--help` unchanged)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def fail(prog: str, exc: BaseException) -> int:
    """Print an exception as one line on stderr and return the exit code 2, for `return fail(...)` in main()."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    print(f"{prog}: error: {text}", file=sys.stderr)
    return 2
