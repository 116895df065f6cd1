"""``softbody client`` argument errors: one line on stderr, exit code 2, no window opened."""

from __future__ import annotations

import socket

import pytest

from softbody_server.cli import main


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--size", "12x"], "--size"),
        (["--size", "4x4"], "16..8192"),
        (["--connect", "nohostport"], "HOST:PORT"),
        (["--frames", "0"], "--frames"),
        (["--rate", "0"], "--rate"),
        (["--texture", "plaid"], "--texture"),
        (["--screenshot", "shot.jpg"], ".png"),
        (["--screenshot", "/no/such/dir/shot.png"], "folder does not exist"),
        (["--connect", "127.0.0.1:{closed}", "--xvfb"], "cannot connect"),
    ],
)
def test_client_cli_errors_are_one_line(argv, message, capsys):
    argv = [a.replace("{closed}", str(_closed_port())) for a in argv]
    if "--xvfb" in argv:
        from conftest import require_xvfb

        require_xvfb()
    assert main(["client", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("softbody: error:") and message in err
    assert "Traceback" not in err and len(err.splitlines()) == 1


def test_serve_refuses_a_public_native_endpoint_without_a_token(capsys):
    argv = ["serve", "cube", "--host", "0.0.0.0", "--port", "0", "--duration", "0"]
    assert main(argv) == 2
    assert "--token is required" in capsys.readouterr().err
