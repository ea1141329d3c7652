"""Fixtures shared by the tests: free local ports and zenoh endpoints, the environment for child
processes, and the chromium flags of the browser tests."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

#: The repository root: child processes run from here with it on their PYTHONPATH.
ROOT = Path(__file__).resolve().parents[1]
#: Data files small enough to live in the repository (tests never read ../shared).
DATA = Path(__file__).resolve().parent / "data"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port():
    """A callable returning a TCP port on 127.0.0.1 that was free a moment ago."""
    return _free_port


@pytest.fixture
def endpoint() -> str:
    """A zenoh endpoint on a free local port."""
    return f"tcp/127.0.0.1:{_free_port()}"


@pytest.fixture
def child_env() -> dict[str, str]:
    """The environment of a child process that imports this checkout (unbuffered output)."""
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
