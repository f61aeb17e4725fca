"""Session-wide test settings."""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    """One torch thread, as auv-train's default (--torch-threads 1): at the tests' small batches a second thread
    only adds synchronisation, and on a loaded 2-core machine it doubles their time."""
    try:
        import torch
    except ImportError:  # a runtime-only install: the torch tests are not collected
        return
    torch.set_num_threads(1)
