"""A module that takes long to import (as torch does), for tests/test_cli_conventions.py's Ctrl-C test."""

import time

time.sleep(60)


def main(argv: list[str] | None = None) -> int:
    return 0
