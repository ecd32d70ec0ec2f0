"""The pty and TCP servers pump bytes between their link and a board-like object."""

from __future__ import annotations

import os
import socket
import stat
import time

import pytest
import serial

from mpitof.emulator.serve import PtyServer, TcpServer

ALL_BYTES = bytes(range(256))


def _recv_exact(sock: socket.socket, n: int, timeout_s: float = 5.0) -> bytes:
    sock.settimeout(timeout_s)
    data = bytearray()
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return bytes(data)


def _wait_until(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


class _BrokenLink:
    """A board whose input handling fails, to show the server reports it."""

    def write(self, data: bytes) -> None:
        raise RuntimeError("board exploded")

    def read(self, max_bytes: int) -> bytes:
        return b""

    def reset(self) -> None:
        pass


# -- pty ----------------------------------------------------------------------------------


def test_pty_path_is_a_terminal_and_raw(loopback):
    with PtyServer(loopback) as server:
        assert stat.S_ISCHR(os.stat(server.path).st_mode)
        with serial.Serial(server.path, timeout=2) as port:
            # Every byte value, including ^C, ^S, ^Q, CR and LF, comes back untouched.
            port.write(ALL_BYTES * 4)
            assert port.read(len(ALL_BYTES) * 4) == ALL_BYTES * 4
        assert loopback.received == len(ALL_BYTES) * 4


def test_pty_survives_client_reopen(loopback):
    with PtyServer(loopback) as server:
        for attempt in range(3):
            with serial.Serial(server.path, timeout=2) as port:
                message = f"open {attempt}".encode()
                port.write(message)
                assert port.read(len(message)) == message
        assert server.running


def test_pty_moves_a_megabyte_intact(loopback):
    payload = os.urandom(1 << 20)
    with PtyServer(loopback) as server, serial.Serial(server.path, timeout=5) as port:
        port.write(payload)
        assert port.read(len(payload)) == payload


def test_pty_close_stops_thread_and_hangs_up_client(loopback):
    server = PtyServer(loopback)
    port = serial.Serial(server.path, timeout=0.5)
    server.close()
    assert not server.running
    with pytest.raises(serial.SerialException):
        port.write(b"x")
        port.read(1)
    port.close()
    server.close()  # idempotent


def test_pty_reports_a_board_failure():
    server = PtyServer(_BrokenLink())
    try:
        with serial.Serial(server.path, timeout=0.5) as port:
            port.write(b"boom")
            assert _wait_until(lambda: not server.running)
        assert isinstance(server.error, RuntimeError)
    finally:
        server.close()


# -- tcp ----------------------------------------------------------------------------------


def test_tcp_listens_on_a_free_loopback_port(loopback):
    with TcpServer(loopback) as server:
        assert server.port > 0
        assert server.url == f"socket://127.0.0.1:{server.port}"
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as client:
            client.sendall(ALL_BYTES)
            assert _recv_exact(client, len(ALL_BYTES)) == ALL_BYTES


def test_tcp_serves_one_client_at_a_time(loopback):
    with TcpServer(loopback) as server:
        first = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        first.sendall(b"one")
        assert _recv_exact(first, 3) == b"one"
        second = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        second.sendall(b"two")
        second.settimeout(0.2)
        with pytest.raises(socket.timeout):
            second.recv(3)  # waits in the backlog while the first is connected
        first.close()
        assert _recv_exact(second, 3) == b"two"
        second.close()
        assert _wait_until(lambda: server.connections == 2)


def test_tcp_new_connection_starts_on_a_clean_stream(loopback):
    with TcpServer(loopback) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as first:
            first.sendall(b"stale reply for the first client")
            # The server has taken the bytes in once the board has seen them.
            assert _wait_until(lambda: loopback.received > 0)
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as second:
            second.sendall(b"fresh")
            assert _recv_exact(second, 5) == b"fresh"


def test_tcp_close_refuses_new_connections(loopback):
    server = TcpServer(loopback)
    port = server.port
    server.close()
    assert not server.running
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=2)
    server.close()  # idempotent


def test_tcp_rejects_a_bad_port(loopback):
    with pytest.raises(ValueError, match="0..65535"):
        TcpServer(loopback, port=70000)


def test_tcp_reports_a_board_failure():
    server = TcpServer(_BrokenLink())
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as client:
            client.sendall(b"boom")
            assert _wait_until(lambda: not server.running)
        assert isinstance(server.error, RuntimeError)
    finally:
        server.close()
