"""sd_notify datagrams on a real unix socket, and the running daemon's READY/WATCHDOG/STOPPING."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmd.runtime.notify import SdNotifier


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5.0)
    yield sock, path
    sock.close()


def _recv(sock: socket.socket) -> dict[str, str]:
    data = sock.recv(4096).decode()
    return dict(line.split("=", 1) for line in data.splitlines())


def test_notifier_messages(notify_socket: tuple[socket.socket, str]) -> None:
    sock, path = notify_socket
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "3000000"})
    assert n.enabled and n.watchdog_period_s == 1.5
    assert n.ready("flying")
    msg = _recv(sock)
    assert msg["READY"] == "1" and msg["STATUS"] == "flying" and msg["MAINPID"] == str(os.getpid())
    assert n.watchdog()
    assert _recv(sock) == {"WATCHDOG": "1"}
    assert n.stopping()
    assert _recv(sock)["STOPPING"] == "1"
    n.close()


def test_abstract_socket() -> None:
    name = f"swarmd-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(5.0)
    try:
        n = SdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.status("hello")
        assert _recv(sock) == {"STATUS": "hello"}
    finally:
        sock.close()


def test_disabled_without_socket_and_watchdog_pid_mismatch() -> None:
    n = SdNotifier({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert not n.enabled and not n.ready() and n.watchdog_period_s is None


def test_send_failure_is_not_raised(tmp_path: Path) -> None:
    n = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert n.ready() is False


def test_daemon_process_notifies_and_stops_on_sigterm_within_2s(
    notify_socket: tuple[socket.socket, str], circle4_path: Path
) -> None:
    sock, path = notify_socket
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000", "SWARMD_KEY": "k" * 32}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarmd",
            "run",
            "--config",
            str(circle4_path),
            "--drone",
            "1",
            "--log-format",
            "json",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert _recv(sock)["READY"] == "1"
        # the hardware of this test machine is missing (no T265, UWB, servo, camera): those
        # tasks fault and retry, reported in STATUS, but none is stalled, so the watchdog is fed
        seen: list[dict[str, str]] = []
        while {"WATCHDOG": "1"} not in seen:
            seen.append(_recv(sock))
        assert all("WATCHDOG" in m or m["STATUS"].startswith("fault in ") for m in seen)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        while True:
            msg = _recv(sock)
            if "STOPPING" in msg:
                break
        code = proc.wait(timeout=5.0)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _, stderr = proc.communicate()
    assert code == 0, stderr
    assert elapsed < 2.0
    assert '"event": "supervisor.cancel"' not in stderr  # every task stopped without being forced
    assert '"event": "daemon.signal"' in stderr and '"drone": 1' in stderr


def test_a_daemon_that_cannot_open_its_swarm_link_exits_with_one_clear_line(
    tmp_path: Path, circle4_path: Path
) -> None:
    """A multicast link on an interface this host does not have (the network not up yet at
    boot): exit 1 (systemd restarts it), the link named, no traceback."""
    text = circle4_path.read_text()
    assert "[comms]" not in text
    config = tmp_path / "swarm.toml"
    config.write_text(text + '\n[comms]\ntransport = "udp"\nudp_interface = "192.0.2.77"\n')
    out = subprocess.run(
        [sys.executable, "-m", "swarmd", "run", "--config", str(config), "--drone", "0"],
        env={**os.environ, "SWARMD_KEY": "k" * 32},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert "cannot open the swarm link (udp multicast 239.255.42.99:47100 on 192.0.2.77)" in (
        out.stderr + out.stdout
    )
