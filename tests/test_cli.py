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


@pytest.mark.parametrize("ep, listen, ok", [
    ("tcp/127.0.0.1:7447", False, True),
    ("tcp/localhost:7447", False, True),
    ("tcp/[::1]:7447", False, True),
    ("tcp/127.0.0.1:0", True, True),
    ("unixsock-stream//tmp/relnav.sock", False, True),
    ("garbage", False, False),
    ("tcp/127.0.0.1", False, False),
    ("tcp/127.0.0.1:port", False, False),
    ("tcp/127.0.0.1:0", False, False),
    ("tcp/127.0.0.1:65536", False, False),
    ("tcp/999.0.0.1:7447", False, False),
    ("tcp/192.0.2.1:7447", True, False),  # TEST-NET-1: not an address of this machine
])
def test_endpoint_checks(ep, listen, ok):
    from tools.cli import ArgumentError, check_endpoint

    if ok:
        check_endpoint(ep, "--connect", listen=listen)
    else:
        with pytest.raises(ArgumentError, match=r"^--connect '"):
            check_endpoint(ep, "--connect", listen=listen)


def test_listen_endpoint_in_use_is_named(free_port):
    import socket

    from tools.cli import ArgumentError, check_endpoint

    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        with pytest.raises(ArgumentError, match="Address already in use"):
            check_endpoint(f"tcp/127.0.0.1:{port}", "--listen", listen=True)


def test_port_and_host_checks():
    from tools.cli import ArgumentError, check_host, check_port

    check_port(1)
    check_port(65535)
    for bad in (0, -1, 65536, 99999):
        with pytest.raises(ArgumentError, match=f"--port {bad}: a TCP port"):
            check_port(bad)
    check_host("127.0.0.1")
    check_host("localhost")
    with pytest.raises(ArgumentError, match="not an address"):
        check_host("999.0.0.1")
    with pytest.raises(ArgumentError, match="cannot listen"):
        check_host("192.0.2.1")


def test_reader_closing_the_pipe_loses_nothing(tmp_path, child_env):
    """``relnav optimize MAP | head -1``: the reader goes after the first line; the command still
    writes its optimised graph, prints no BrokenPipeError and exits with its own code (0)."""
    from pathlib import Path

    src = Path(__file__).parent / "data" / "intel.g2o"
    out = tmp_path / "intel_opt.g2o"
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "optimize", str(src), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env, cwd=tmp_path)
    first = p.stdout.readline()
    p.stdout.close()  # the reader is gone: every later line of the command hits a closed pipe
    err = p.stderr.read().decode()
    rc = p.wait(timeout=120)
    assert b"intel.g2o" in first
    assert rc == 0, err
    assert "BrokenPipe" not in err and "Exception ignored" not in err, err
    n_in = sum(1 for line in src.read_text().splitlines() if line.startswith("VERTEX"))
    n_out = sum(1 for line in out.read_text().splitlines() if line.startswith("VERTEX"))
    assert n_out == n_in > 1000
