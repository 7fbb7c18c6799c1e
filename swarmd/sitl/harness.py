"""Multi-process SITL: N vehicles, the sensor service and N ``swarmd run`` daemons, by PID.

:class:`SitlSwarm` starts, for the first ``n`` drones of a SITL config:

1. one PX4-behaving vehicle per drone (``python -m swarmd.sitl.vehicle``), ready when its truth
   stream reports a valid position;
2. the sensor-emulation service (``python -m swarmd.sitl.sensors``), ready when it answers a
   ping with fresh truth from every vehicle;
3. one daemon per drone (``python -m swarmd run --config RUN --drone i``), ready when it sends
   ``READY=1`` on its own ``sd_notify`` socket (``$NOTIFY_SOCKET``, a datagram socket in the
   run directory).

Isolation: with ``free_ports`` (the default) every port -- MAVLink, truth, service, the
daemons' unicast UDP link and the command port -- is picked free for the run and written to a
run config in the run directory; every run gets a fresh ``sitl.run_token`` and (unless
``$SWARMD_KEY`` is set) a fresh swarm key, so two runs never talk to each other's processes.

Cleanup: every PID is recorded (:attr:`SitlSwarm.pids`, and ``pids.json`` in the run directory);
:meth:`SitlSwarm.close` stops daemons, service and vehicles in that order (SIGTERM, SIGKILL after
a grace period), by PID only. Logs are in ``<run_dir>/logs``; a temporary run directory is kept
after a failure (its path is logged) and removed otherwise. It runs on ``with`` exit, after a failed start, and at interpreter
exit; children also get ``PR_SET_PDEATHSIG`` (SIGTERM when the starting thread dies -- start the
swarm from the main thread) and the service exits when its stdin pipe closes.

Usage::

    with SitlSwarm("configs/sitl4.toml", n=4) as swarm:
        swarm.cli("takeoff")
        ...
        positions = [s["pos_ned"] for s in swarm.truth()]
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import json
import math
import os
import re
import secrets
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.sitl import wire
from swarmd.sitl.config import SitlConfig
from swarmd.sitl.ports import free_udp_ports
from swarmd.sitl.process import VehicleProcess
from swarmd.sitl.setup import SitlSetup, load_sitl_setup, parse_sitl_setup, schema_has_sitl

log = structlog.get_logger(__name__)

Truth = dict[str, Any]
_PR_SET_PDEATHSIG = 1


class SitlError(RuntimeError):
    """The SITL swarm could not be started, or one of its processes failed."""


def _die_with_parent() -> None:  # pragma: no cover (runs in the child between fork and exec)
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class ManagedProcess:
    """One child process: command, log file, PID; stopped by PID only."""

    name: str
    cmd: list[str]
    log_path: Path
    env: dict[str, str] = field(default_factory=dict)
    stdin_pipe: bool = False
    proc: subprocess.Popen[bytes] | None = None

    def start(self) -> ManagedProcess:
        if self.running:
            raise SitlError(f"{self.name} is already running (pid {self.pid})")
        env = {**os.environ, **self.env}
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen(
                self.cmd,
                stdin=subprocess.PIPE if self.stdin_pipe else subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,  # a terminal's Ctrl-C reaches the harness, which tears down
                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            )
        return self

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None

    def signal(self, sig: signal.Signals) -> None:
        if self.running:
            assert self.proc is not None
            self.proc.send_signal(sig)

    def terminate(self) -> None:
        """Send SIGTERM (without waiting)."""
        if self.proc is not None and self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        self.signal(signal.SIGTERM)

    def wait(self, timeout_s: float) -> bool:
        """Wait for exit; SIGKILL if still running after ``timeout_s``. True if it exited cleanly."""
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout_s)
            return True
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
            return False

    def stop(self, timeout_s: float = 5.0) -> bool:
        self.terminate()
        return self.wait(timeout_s)

    def kill(self) -> None:
        """SIGKILL at once (a crash)."""
        if self.running:
            assert self.proc is not None
            self.proc.kill()
            self.proc.wait(5.0)

    def log_tail(self, lines: int = 20) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


# ---------------------------------------------------------------------------------- run config


def free_port_block(n: int, *, attempts: int = 50) -> int:
    """A base port ``b`` with ``b .. b + n - 1`` all free on 127.0.0.1 (UDP), for unicast links."""
    for _ in range(attempts):
        base = secrets.randbelow(60000 - 20000 - n) + 20000
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise SitlError(f"no block of {n} free UDP ports found")


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_dumps(data: dict[str, Any]) -> str:
    """Serialise a parsed TOML document (tables, arrays of tables, scalars, arrays) back to TOML."""
    lines: list[str] = []
    _emit_table(lines, [], data)
    return "\n".join(lines).lstrip("\n") + "\n"


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _emit_table(lines: list[str], path: list[str], table: dict[str, Any]) -> None:
    for k, v in table.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in table.items():
        sub = [*path, _key(k)]
        if isinstance(v, dict):
            lines += ["", f"[{'.'.join(sub)}]"]
            _emit_table(lines, sub, v)
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{'.'.join(sub)}]]"]
                _emit_table(lines, sub, item)


def _url_port(url: str) -> int:
    m = re.search(r":(\d+)$", url)
    if m is None:
        raise SitlError(f"mavlink_url {url!r} has no port")
    return int(m.group(1))


@dataclass(frozen=True)
class RunPlan:
    """What one run uses: the rewritten config and every port of every process."""

    setup: SitlSetup
    mavlink_ports: list[int]
    vehicle_ports: list[int]
    truth_ports: list[int]


def plan_run(source: SitlSetup, n: int | None, *, free_ports: bool, token: str) -> RunPlan:
    """The run's config: the first ``n`` drones, SITL-safe comms, the ports, a fresh token."""
    data = json.loads(json.dumps(source.data))  # deep copy of plain TOML data
    count = source.swarm.n_drones if n is None else n
    if not 1 <= count <= source.swarm.n_drones:
        raise SitlError(f"n={n}: the config has drones 0..{source.swarm.n_drones - 1}")
    data["drones"] = data["drones"][:count]
    sitl_data = dict(data.get("sitl", {}))
    comms = dict(data.get("comms", {}))
    comms.update(transport="udp", udp_interface="127.0.0.1")
    if free_ports:
        block = free_port_block(count + 1)
        ports = free_udp_ports(3 * count + 2)
        while any(block <= p <= block + count for p in ports):
            ports = free_udp_ports(3 * count + 2)
        mav, veh, truth = ports[:count], ports[count : 2 * count], ports[2 * count : 3 * count]
        sitl_data["service_port"] = ports[3 * count]
        sitl_data["truth_ports"] = truth
        for d, p in zip(data["drones"], mav, strict=True):
            d["mavlink_url"] = f"udpin://127.0.0.1:{p}"
        comms["udp_port"] = block
        comms["command_port"] = ports[3 * count + 1]
        comms["udp_peers"] = []
    else:
        base = SitlConfig.model_validate(sitl_data)
        mav = [_url_port(d["mavlink_url"]) for d in data["drones"]]
        veh = [base.vehicle_base_port + i for i in range(count)]
        truth = [base.truth_port(i) for i in range(count)]
    data["comms"] = comms
    sitl_data["run_token"] = token
    sitl_data["idle_exit_s"] = 0.0  # the harness ends the service (stdin pipe, SIGTERM, PDEATHSIG)
    data["sitl"] = sitl_data
    swarm_section = dict(data["swarm"])
    swarm_section.pop("secret_file", None)
    swarm_section["secret_env"] = "SWARMD_KEY"
    data["swarm"] = swarm_section
    return RunPlan(parse_sitl_setup(data, origin="<sitl run>"), mav, veh, truth)


# -------------------------------------------------------------------------------------- swarm


class SitlSwarm:
    """N vehicles + sensor service + N daemons on loopback; a context manager (see module doc).

    ``config``: a SITL config path (or an already loaded :class:`SitlSetup`); ``n``: use its first
    ``n`` drones (all by default); ``daemons=False`` starts only vehicles and the service (driver
    tests, or daemons started by hand). ``vehicle_params`` are PX4 parameters for every vehicle.
    """

    def __init__(
        self,
        config: Path | str | SitlSetup,
        n: int | None = None,
        *,
        run_dir: Path | str | None = None,
        free_ports: bool = True,
        daemons: bool = True,
        seed: int | None = None,
        vehicle_params: dict[str, float] | None = None,
        ready_timeout_s: float = 30.0,
        stop_timeout_s: float = 5.0,
        daemon_args: Sequence[str] = (),
    ) -> None:
        self.source = config if isinstance(config, SitlSetup) else load_sitl_setup(config)
        self.n_requested = n
        self.free_ports = free_ports
        self.with_daemons = daemons
        self.seed = seed
        self.vehicle_params = dict(vehicle_params or {})
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.daemon_args = list(daemon_args)
        self._own_run_dir = run_dir is None
        self.run_dir = (
            Path(run_dir) if run_dir is not None else Path(tempfile.mkdtemp(prefix="swarmd-sitl-"))
        )
        env_key = os.environ.get("SWARMD_KEY", "")
        self.key_generated = len(env_key.encode()) < 16
        self.key = secrets.token_hex(16) if self.key_generated else env_key
        self.vehicles: list[ManagedProcess] = []
        self.service: ManagedProcess | None = None
        self.daemons: list[ManagedProcess] = []
        self.plan: RunPlan | None = None
        self.config_path = self.run_dir / "swarm.toml"
        self.service_config_path = self.config_path
        self._notify: list[socket.socket] = []
        self._drainer: threading.Thread | None = None
        self._truth_sock: socket.socket | None = None
        self._closed = False
        self._stopped: set[str] = set()  # processes killed on purpose (failsafe tests)
        atexit.register(self.close)

    # ---------------------------------------------------------------- properties
    @property
    def swarm_config(self) -> SwarmConfig:
        assert self.plan is not None, "start() first"
        return self.plan.setup.swarm

    @property
    def sitl(self) -> SitlConfig:
        assert self.plan is not None, "start() first"
        return self.plan.setup.sitl

    @property
    def n(self) -> int:
        return self.swarm_config.n_drones

    @property
    def processes(self) -> list[ManagedProcess]:
        return [*self.vehicles, *([self.service] if self.service else []), *self.daemons]

    @property
    def pids(self) -> dict[str, int]:
        """Every process started in this run, by name (including ones that exited)."""
        return {p.name: p.pid for p in self.processes if p.pid is not None}

    def mavlink_url(self, i: int) -> str:
        return self.swarm_config.drone(i).mavlink_url

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> SitlSwarm:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close(keep_logs=exc is not None)

    def start(self) -> SitlSwarm:
        """Start everything and wait for readiness; on any failure tear down and raise."""
        try:
            self._start()
        except BaseException:
            self.close(keep_logs=True)
            raise
        return self

    def _start(self) -> None:
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.plan = plan_run(
            self.source, self.n_requested, free_ports=self.free_ports, token=secrets.token_hex(8)
        )
        self._write_configs()
        deadline = time.monotonic() + self.ready_timeout_s
        # All at once: each waits for the others by itself (truth re-asked, MAVLink awaited).
        for i in range(self.n):
            self.vehicles.append(self._launch(self._vehicle_process(i)))
        self.service = self._launch(self._service_process())
        if self.with_daemons:
            for i in range(self.n):
                self.daemons.append(self._launch(self._daemon_process(i)))
        self._wait(deadline, "vehicles", self._vehicles_ready)
        self._wait(deadline, "sensor service", self._service_ready)
        ready = [False] * len(self.daemons)
        self._wait(deadline, "daemons", lambda: self._daemons_ready(ready))
        if self._notify:
            self._drainer = threading.Thread(target=self._drain_notify, name="sitl-notify")
            self._drainer.start()
        log.info("sitl.harness.ready", run_dir=str(self.run_dir), pids=self.pids)

    def _write_configs(self) -> None:
        assert self.plan is not None
        data = self.plan.setup.data
        if schema_has_sitl():
            self.config_path.write_text(toml_dumps(data))
            self.service_config_path = self.config_path
        else:  # daemons get a pure SwarmConfig until the schema carries [sitl]
            self.config_path.write_text(toml_dumps({k: v for k, v in data.items() if k != "sitl"}))
            self.service_config_path = self.run_dir / "sitl.toml"
            self.service_config_path.write_text(toml_dumps(data))

    def _launch(self, proc: ManagedProcess) -> ManagedProcess:
        proc.start()
        (self.run_dir / "pids.json").write_text(json.dumps(self.pids, indent=1))
        log.debug("sitl.harness.started", name=proc.name, pid=proc.pid)
        return proc

    def _log(self, name: str) -> Path:
        return self.run_dir / "logs" / f"{name}.log"

    def _vehicle_process(self, i: int) -> ManagedProcess:
        assert self.plan is not None
        d = self.swarm_config.drone(i)
        start = d.start_ned if d.start_ned is not None else (0.0, 1.5 * i, 0.0)
        vp = VehicleProcess(
            instance=i,
            params=self.vehicle_params,
            start_ned=(start[0], start[1], 0.0),
            port=self.plan.mavlink_ports[i],
            local_port=self.plan.vehicle_ports[i],
            truth_port=self.plan.truth_ports[i],
        )
        return ManagedProcess(f"vehicle-{i}", vp.command(), self._log(f"vehicle-{i}"))

    def _service_process(self) -> ManagedProcess:
        cmd = [
            sys.executable,
            "-m",
            "swarmd.sitl.sensors",
            "--config",
            str(self.service_config_path),
            "--exit-on-stdin-eof",
            "--log-format",
            "json",
        ]
        if self.seed is not None:
            cmd += ["--seed", str(self.seed)]
        return ManagedProcess("sensors", cmd, self._log("sensors"), stdin_pipe=True)

    def _daemon_process(self, i: int) -> ManagedProcess:
        path = self.run_dir / f"notify-{i}.sock"
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(str(path))
        sock.setblocking(False)
        self._notify.append(sock)
        cmd = [
            sys.executable,
            "-m",
            "swarmd",
            "run",
            "--config",
            str(self.config_path),
            "--drone",
            str(i),
            "--log-format",
            "json",
            *self.daemon_args,
        ]
        env = {"NOTIFY_SOCKET": str(path), "SWARMD_KEY": self.key}
        return ManagedProcess(f"daemon-{i}", cmd, self._log(f"daemon-{i}"), env=env)

    def _check_alive(self, ignore: set[str] | None = None) -> None:
        for p in self.processes:
            if not p.running and p.name not in (ignore or set()):
                raise SitlError(
                    f"{p.name} (pid {p.pid}) exited with code {p.returncode}; log "
                    f"{p.log_path}:\n{p.log_tail()}"
                )

    def _wait(self, deadline: float, what: str, ready: Callable[[], bool]) -> None:
        while True:
            self._check_alive()
            if ready():
                return
            if time.monotonic() > deadline:
                raise SitlError(
                    f"{what} not ready within {self.ready_timeout_s} s ({self.run_dir})"
                )
            time.sleep(0.05)

    def _vehicles_ready(self) -> bool:
        try:
            states = self.truth(timeout_s=0.5)
        except SitlError:
            return False
        # Position validity needs external vision (the daemon's odometry): not a readiness gate.
        return all(float(s.get("t", 0.0)) > 0.0 for s in states)

    def _service_ready(self) -> bool:
        pong = self.ping_service(timeout_s=0.3)
        return pong is not None and pong.drones_with_truth >= self.n

    def _daemons_ready(self, ready: list[bool]) -> bool:
        for i, sock in enumerate(self._notify):
            with contextlib.suppress(BlockingIOError):
                while True:
                    msg = sock.recv(4096).decode(errors="replace")
                    if "READY=1" in msg.split("\n"):
                        ready[i] = True
        return all(ready)

    def _drain_notify(self) -> None:
        """Read the daemons' ``sd_notify`` datagrams (watchdog pings) as systemd would, until
        :meth:`close`: an unread datagram socket is full after ~10 and the daemons' sends fail."""
        while not self._closed:
            readable, _, _ = select.select(self._notify, [], [], 0.2)
            for sock in readable:
                with contextlib.suppress(OSError):
                    sock.recv(4096)

    def close(self, *, keep_logs: bool = False) -> None:
        """Stop every process by PID (daemons, service, vehicles); idempotent.

        A temporary run directory is removed unless ``keep_logs`` (set after a failure) or
        ``$SWARMD_SITL_KEEP=1``; a given ``run_dir`` is always kept.
        """
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        for group in (self.daemons, [self.service] if self.service else [], self.vehicles):
            for p in group:
                p.terminate()
            for p in group:
                if not p.wait(self.stop_timeout_s):
                    log.warning("sitl.harness.killed", name=p.name, pid=p.pid)
        if self._drainer is not None:
            self._drainer.join()
        for sock in self._notify:
            sock.close()
        if self._truth_sock is not None:
            self._truth_sock.close()
        if keep_logs or os.environ.get("SWARMD_SITL_KEEP") == "1" or not self._own_run_dir:
            if self.processes:
                log.warning("sitl.harness.logs_kept", run_dir=str(self.run_dir))
        else:
            shutil.rmtree(self.run_dir, ignore_errors=True)

    # ---------------------------------------------------------------- test helpers
    def truth(self, timeout_s: float = 1.0, drones: Sequence[int] | None = None) -> list[Truth]:
        """The current true state of every vehicle (or of ``drones``, in that order): JSON
        objects of :mod:`swarmd.sitl.vehicle`, positions in the common NED frame."""
        assert self.plan is not None, "start() first"
        if self._truth_sock is None:
            self._truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._truth_sock.bind(("127.0.0.1", 0))
        sock = self._truth_sock
        sock.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            while True:
                sock.recv(65536)  # stale stream lines
        which = list(range(self.n)) if drones is None else list(drones)
        ports = [self.plan.truth_ports[i] for i in which]
        for p in ports:
            with contextlib.suppress(OSError):
                sock.sendto(b"?", ("127.0.0.1", p))
        got: dict[int, Truth] = {}
        deadline = time.monotonic() + timeout_s
        while len(got) < len(ports):
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [i for i, p in zip(which, ports, strict=True) if p not in got]
                raise SitlError(f"no truth from vehicle(s) {missing} within {timeout_s} s")
            sock.settimeout(left)
            try:
                data, addr = sock.recvfrom(65536)
            except (TimeoutError, ConnectionRefusedError):
                continue
            if addr[1] not in ports:  # a late answer to an earlier query of other vehicles
                continue
            with contextlib.suppress(ValueError):
                state = json.loads(data)
                if isinstance(state, dict):
                    got[addr[1]] = state
        return [got[p] for p in ports]

    def wait_until(
        self,
        predicate: Callable[[list[Truth]], bool],
        timeout_s: float,
        poll_s: float = 0.1,
        drones: Sequence[int] | None = None,
    ) -> list[Truth]:
        """Poll :meth:`truth` (of ``drones``) until ``predicate`` holds, else :class:`SitlError`
        naming the last state. A process that dies meanwhile (other than one killed on purpose)
        fails the wait at once, with its log tail."""
        deadline = time.monotonic() + timeout_s
        states: list[Truth] = []
        while True:
            self._check_alive(ignore=self._stopped)
            states = self.truth(drones=drones)
            if predicate(states):
                return states
            if time.monotonic() > deadline:
                summary = [(s.get("mode"), s.get("pos_ned")) for s in states]
                raise SitlError(f"truth condition not met within {timeout_s} s; last: {summary}")
            time.sleep(poll_s)

    def record(
        self, duration_s: float, period_s: float = 0.1, drones: Sequence[int] | None = None
    ) -> list[tuple[float, list[Truth]]]:
        """Sample the vehicles' truth for ``duration_s``: ``(seconds since start, states)``."""
        rows: list[tuple[float, list[Truth]]] = []
        t0 = time.monotonic()
        while (now := time.monotonic()) - t0 < duration_s:
            rows.append((now - t0, self.truth(drones=drones)))
            time.sleep(max(0.0, period_s - (time.monotonic() - now)))
        return rows

    def positions_ned(self) -> NDArray[np.float64]:
        """True positions ``(N, 3)`` of every vehicle, common NED frame, m."""
        return np.array([s["pos_ned"] for s in self.truth()], dtype=np.float64)

    def ping_service(self, timeout_s: float = 0.5) -> wire.Pong | None:
        """The service's answer to a ping (vehicles with fresh truth, subscriptions), or None."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(timeout_s)
            sock.connect((self.sitl.host, self.sitl.service_port))
            try:
                sock.send(wire.encode(wire.Ping(), token=self.sitl.token, drone=0, seq=1))
                packet = wire.decode(sock.recv(2048), token=self.sitl.token)
            except (OSError, wire.WireError):
                return None
        return packet.body if isinstance(packet.body, wire.Pong) else None

    def cli(
        self, *args: str, timeout_s: float = 60.0, check: bool = False
    ) -> subprocess.CompletedProcess[str]:
        """Run ``swarmd ARGS... --config RUN_CONFIG`` as the operator would (with the run's key)."""
        argv = list(args)
        if "--config" not in argv:
            argv += ["--config", str(self.config_path)]
        result = subprocess.run(
            [sys.executable, "-m", "swarmd", *argv],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env={**os.environ, "SWARMD_KEY": self.key},
            check=False,
        )
        if check and result.returncode != 0:
            raise SitlError(
                f"swarmd {' '.join(args)} exited {result.returncode}:\n{result.stdout}{result.stderr}"
            )
        return result

    def stop_daemon(self, i: int) -> None:
        """SIGTERM daemon ``i`` without waiting (``systemctl stop``: it lands first if airborne)."""
        self._stopped.add(self.daemons[i].name)
        self.daemons[i].terminate()

    def kill_daemon(self, i: int) -> None:
        """SIGKILL daemon ``i`` (a crashed daemon: its autopilot must fall into failsafe)."""
        self._stopped.add(self.daemons[i].name)
        self.daemons[i].kill()

    def kill_vehicle(self, i: int) -> None:
        """SIGKILL vehicle ``i`` (lost MAVLink link)."""
        self._stopped.add(self.vehicles[i].name)
        self.vehicles[i].kill()

    def restart_vehicle(self, i: int) -> None:
        """Start vehicle ``i`` again on the same ports (after :meth:`kill_vehicle`)."""
        self.vehicles[i].start()
        self._stopped.discard(self.vehicles[i].name)
        (self.run_dir / "pids.json").write_text(json.dumps(self.pids, indent=1))

    def dead(self) -> list[ManagedProcess]:
        """Processes that are no longer running."""
        return [p for p in self.processes if not p.running]
