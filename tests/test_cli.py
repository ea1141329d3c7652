"""The relnav command line: --help lists every command; each command's --help works."""

import subprocess
import sys

import pytest

from tools.cli import COMMANDS


def relnav(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, timeout=120)


def test_top_level_help_lists_every_command():
    r = relnav("--help")
    assert r.returncode == 0
    for name, _, help_ in COMMANDS:
        assert name in r.stdout
    # and nothing heavy was imported to print it
    r = subprocess.run([sys.executable, "-c", "import sys, tools.cli; tools.cli.build_parser(); "
                        "print(sorted(m for m in ('open3d', 'gtsam', 'cv2') if m in sys.modules))"],
                       capture_output=True, text=True)
    assert r.stdout.strip() == "[]"


@pytest.mark.parametrize("name", [c for c, _, _ in COMMANDS])
def test_each_command_has_help(name):
    r = relnav(name, "--help")
    assert r.returncode == 0, r.stderr
    assert f"relnav {name}" in r.stdout


def test_unknown_command_is_an_error():
    r = relnav("fly-to-the-moon")
    assert r.returncode == 2 and "invalid choice" in r.stderr
