"""Fixtures shared by the runtime tests."""

import socket

import pytest


@pytest.fixture
def notify_socket(tmp_path):
    """A datagram socket standing in for systemd's; yields (address for $NOTIFY_SOCKET, socket)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify")
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()
