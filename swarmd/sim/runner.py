"""``Simulation``: N complete drone daemons on one virtual clock, flying a scripted mission.

Every drone runs the daemon built by :func:`swarmd.daemon.build.build_drone` -- the flight
tasks -- with the simulator's drivers: :mod:`swarmd.sim.ports` (VIO, UWB ranging, radio),
:class:`swarmd.sim.autopilot.SimAutopilot` (PX4), a Dynamixel servo simulated at the packet
level (:class:`swarmd.servo.simulated.SimulatedServo`, spoken to by the real driver), and a
camera whose frames are geometric (projected marker corners through the real PnP path) or
rendered images searched by the real ArUco detector. The world steps the vehicles at 100 Hz.

The operator is scripted and speaks the authenticated protocol over the radio like the CLI:
wait until every drone is ready, take off, start the formation with the swarm's positions,
wait for the formation to finish, land.
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd import planning
from swarmd.comms.codec import SwarmCodec
from swarmd.comms.link import SwarmLink
from swarmd.comms.messages import OPERATOR, Ack, CommandKind
from swarmd.comms.operator import command_and_collect
from swarmd.config import SwarmConfig
from swarmd.daemon.app import Daemon
from swarmd.daemon.build import DronePorts, DroneRuntime, build_drone, prepare_kernels
from swarmd.daemon.state import DetectionFrame, PhaseDatum
from swarmd.runtime.clock import Clock, VirtualClock, ticks
from swarmd.runtime.notify import SdNotifier
from swarmd.servo.control_table import servo_model
from swarmd.servo.driver import open_servo
from swarmd.servo.link import SimulatedLink
from swarmd.servo.simulated import SimulatedServo
from swarmd.sim.autopilot import SimAutopilot
from swarmd.sim.camera_pool import CameraPool
from swarmd.sim.metrics import FlightMetrics, TruthHistory
from swarmd.sim.ports import SimCamera, SimRadio, SimRanging, SimVio
from swarmd.sim.recording import FlightRecorder
from swarmd.sim.world import World

log = structlog.get_logger(__name__)

WORLD_DT_S = 0.01
METRICS_DT_S = 0.05
CameraMode = Literal["geometric", "rendered"]


class FaultInjection(Protocol):
    """Something that goes wrong during a simulated flight (see :mod:`swarmd.sim.faults`)."""

    def prepare(self, sim: Simulation) -> None:
        """Called before the drones are built (e.g. to give one drone its own clock)."""
        ...

    def hook(self, sim: Simulation) -> Callable[[float], None]:
        """The per-world-step function that injects the fault when its time comes."""
        ...


@dataclass(frozen=True)
class SimOptions:
    """One run's choices (``None`` keeps the config's value)."""

    speed_mps: float | None = None
    hold_s: float | None = None
    vision: Literal["active", "fixed"] | None = None
    use_uwb: bool = True
    use_vision: bool = True
    camera: CameraMode = "geometric"
    seed: int = 0
    log_path: Path | None = None
    max_sim_s: float = 900.0
    faults: tuple[FaultInjection, ...] = ()
    #: processes making the simulated camera frames while the loop runs (``swarmd sim``: 1);
    #: 0 = in this process (no start-up cost: short runs, tests, sweeps)
    camera_workers: int = 0


def configure(cfg: SwarmConfig, opts: SimOptions) -> SwarmConfig:
    """``cfg`` with the run's options and ablations applied (validated again)."""
    data = cfg.model_dump()
    if opts.speed_mps is not None:
        data["formation"]["speed_mps"] = opts.speed_mps
    if opts.hold_s is not None:
        data["formation"]["hold_s"] = opts.hold_s
    if opts.vision is not None:
        data["vision"]["mode"] = opts.vision
    data["estimator"]["use_uwb"] = opts.use_uwb and cfg.estimator.use_uwb
    data["estimator"]["use_vision"] = opts.use_vision and cfg.estimator.use_vision
    return SwarmConfig.model_validate(data)


def sim_key(seed: int) -> bytes:
    """The simulated swarm's key (deterministic per seed; the simulator never reads a secret)."""
    return hashlib.sha256(f"swarmd-sim-{seed}".encode()).digest()


@dataclass
class SimDrone:
    index: int
    runtime: DroneRuntime
    daemon: Daemon
    autopilot: SimAutopilot
    servo: SimulatedServo
    vio: SimVio
    ranging: SimRanging
    radio: SimRadio
    camera: SimCamera | None = None


@dataclass
class FlightTrace:
    """Time series kept for plots (``trace=True``): truth, drone 0's estimate of drone 1,
    whether drone 0 saw drone 1, and the formation-phase flags, every metrics sample."""

    t: list[float] = field(default_factory=list)
    pos_ned: list[NDArray[np.float64]] = field(default_factory=list)
    est_01_ned: list[NDArray[np.float64]] = field(default_factory=list)
    seen_01: list[bool] = field(default_factory=list)
    in_formation: list[bool] = field(default_factory=list)


@dataclass
class SimReport:
    """What :meth:`Simulation.run` returns."""

    metrics: dict[str, Any]
    sim_seconds: float
    wall_seconds: float
    completed: bool
    phases: list[list[tuple[float, str, str]]]
    faults: list[str]
    options: dict[str, Any] = field(default_factory=dict)
    trace: FlightTrace | None = None
    #: CPU seconds per daemon task, summed over the drones (simulated drivers included: the
    #: camera task's share holds ``camera_model_cpu_s``); not in :meth:`as_json`, which is
    #: reproducible per seed
    task_cpu_s: dict[str, float] = field(default_factory=dict)
    camera_model_cpu_s: float = 0.0  # the simulated cameras: projection or rendering

    def as_json(self) -> dict[str, Any]:
        """Strict JSON: a metric without samples (NaN) is ``null``."""
        return {
            **{
                k: None if isinstance(v, float) and not math.isfinite(v) else v
                for k, v in self.metrics.items()
            },
            "sim_seconds": round(self.sim_seconds, 3),
            "wall_seconds": round(self.wall_seconds, 3),
            "completed": self.completed,
            "faults": self.faults,
            "options": self.options,
        }


class Simulation:
    """See the module docstring; build with a config and :class:`SimOptions`, then ``await run()``."""

    def __init__(
        self, cfg: SwarmConfig, opts: SimOptions | None = None, *, trace: bool = False
    ) -> None:
        self.opts = opts or SimOptions()
        self.cfg = configure(cfg, self.opts)
        self.clock = VirtualClock()
        self.world = World(self.cfg, self.opts.seed, n_radio_nodes=self.cfg.n_drones + 1)
        self.key = sim_key(self.opts.seed)
        self.drones: list[SimDrone] = []
        self.metrics = FlightMetrics(self.cfg.n_drones)
        self.truth = TruthHistory()
        self.plans = planning.PlanCache()  # every drone plans from the same reference: solve once
        self.last_seen = np.full((self.cfg.n_drones, self.cfg.n_drones), -math.inf)
        self.recorder: FlightRecorder | None = None
        self.operator_radio = SimRadio(self.world, self.cfg.n_drones, self.clock)
        self.mission_log: list[str] = []
        self.hooks: list[Callable[[float], None]] = []  # fault injection, called every world step
        self.trace = FlightTrace() if trace else None
        self.camera_pool: CameraPool | None = None
        self.drone_clocks: dict[int, Clock] = {}
        self.daemon_tasks: list[asyncio.Task[int]] = []
        self.killed: set[int] = set()
        self.hidden_markers: set[int] = set()  # markers no camera can see (fault injection)
        self.blind_from_start: set[int] = set()  # cameras that never see (fault injection)
        for fault in self.opts.faults:
            fault.prepare(self)

    # -- construction ----------------------------------------------------------------------------
    def drone_clock(self, i: int) -> Clock:
        """Drone ``i``'s clock (the shared virtual clock, unless a fault gave it its own view)."""
        return self.drone_clocks.get(i, self.clock)

    def kill(self, i: int) -> None:
        """Drone ``i``'s daemon dies at once (SIGKILL): no task runs again, its radio is silent.

        Its autopilot flies on alone, as PX4 would, into its offboard-loss failsafe.
        """
        self.drones[i].radio.mute = True
        task = self.daemon_tasks[i]
        if not task.done():
            task.cancel()
        self.killed.add(i)

    async def _build_drone(self, i: int) -> SimDrone:
        cfg, world = self.cfg, self.world
        clock = self.drone_clock(i)
        d = cfg.drone(i)
        autopilot = SimAutopilot(world.vehicles[i], self.clock)  # PX4 keeps its own time
        vio, ranging, radio = (
            SimVio(world, i, clock),
            SimRanging(world, i, clock),
            SimRadio(world, i, clock),
        )
        model = servo_model(d.servo.model, cfg.vision.servo_protocol)
        servo = SimulatedServo(
            model, d.servo.id, max_speed_rad_s=math.radians(cfg.sim.servo_rate_dps)
        )
        # the servo's shaft moves in world time; the driver times out on the daemon's clock
        device = await open_servo(d.servo, cfg.vision, clock, link=SimulatedLink(servo, self.clock))
        # the camera runs even with use_vision off: the initialization needs it (only the
        # in-flight fusion drops detections -- the paper's "without active vision")
        camera = SimCamera(world, i, clock, servo, mode=self.opts.camera)
        camera.hidden = self.hidden_markers
        camera.blind = i in self.blind_from_start
        ports = DronePorts(vio, ranging, radio, autopilot, servo=device, camera=camera)
        rt = build_drone(cfg, i, ports, clock, key=self.key, planner=self.plans.plan)
        rt.state.detections.subscribe(self._seen_by(i))
        daemon = Daemon(
            cfg,
            i,
            clock=clock,
            notifier=SdNotifier({}),
            extra_tasks=lambda _d: rt.specs,
            shutdown_grace_s=0.0,
        )
        return SimDrone(i, rt, daemon, autopilot, servo, vio, ranging, radio, camera)

    def _seen_by(self, i: int) -> Callable[[DetectionFrame], None]:
        def seen(frame: DetectionFrame) -> None:
            for peer, det in frame.detections.items():
                self.last_seen[i, peer] = det.t

        return seen

    # -- the world and the operator --------------------------------------------------------------
    async def _world_loop(self) -> None:
        k = 0
        async for now in ticks(self.clock, WORLD_DT_S):
            for hook in self.hooks:
                hook(now)
            for d in self.drones:
                d.autopilot.tick()
            self.world.step(WORLD_DT_S)
            pos = self.world.positions_ned()
            self.truth.push(now + WORLD_DT_S, pos)
            radios = [d.radio for d in self.drones] + [self.operator_radio]
            for receiver, payload, _t in self.world.radio.due(now):
                radio = radios[receiver]
                radio.inbox.put(payload, radio.clock.now())  # stamped on the receiver's clock
            k += 1
            if k % round(METRICS_DT_S / WORLD_DT_S) == 0:
                self._sample(now, pos)

    def _sample(self, now: float, pos: np.ndarray) -> None:
        """One metrics sample at ``now`` of the true positions ``pos`` (after this step)."""
        phases = [d.runtime.flight.phase.value for d in self.drones]
        estimates: list[tuple[np.ndarray, np.ndarray] | None] = []
        for d in self.drones:
            clock = self.drone_clock(d.index)
            est = d.runtime.state.estimate.fresh(clock.now(), self.cfg.safety.estimate_timeout_s)
            true = None if est is None else self.truth.at(est.t - clock.now() + now)
            estimates.append(None if est is None or true is None else (est.rel_pos_ned, true))
        order = self.drones[0].runtime.flight.formation
        ref_t = None
        if order is not None:
            self.metrics.set_reference(order.reference)
            ref_t = now - order.t0
        airborne = any(not v.state.landed for v in self.world.vehicles)
        self.metrics.sample(
            now, pos, airborne, [p == "formation" for p in phases], estimates, self.last_seen, ref_t
        )
        if self.recorder is not None:
            self._record(now, pos, estimates, phases)
        if self.trace is not None:
            tr = self.trace
            tr.t.append(now)
            tr.pos_ned.append(pos.copy())
            est0 = estimates[0]
            tr.est_01_ned.append(est0[0][1].copy() if est0 is not None else np.full(3, np.nan))
            tr.seen_01.append(now - self.last_seen[0, 1] <= self.metrics.fresh_s)
            tr.in_formation.append(phases[0] == "formation")

    def _record(self, now: float, pos: np.ndarray, estimates: list[Any], phases: list[str]) -> None:
        assert self.recorder is not None
        rec = self.recorder
        states = [v.state for v in self.world.vehicles]
        rec.write("/truth", now, {
            "t": now, "pos_ned": pos.tolist(), "vel_ned": [s.vel_ned.tolist() for s in states],
            "rpy_rad": [[s.roll_rad, s.pitch_rad, s.yaw_rad] for s in states],
        })  # fmt: skip
        for d, est, phase in zip(self.drones, estimates, phases, strict=True):
            if est is not None:
                rec.write(
                    f"/estimate/{d.index}",
                    now,
                    {"t": now, "rel_pos_ned": est[0].tolist(), "phase": phase},
                )
            sp = d.runtime.state.setpoint.value()
            if sp is not None:
                rec.write(f"/setpoint/{d.index}", now, {
                    "t": sp.t, "vel_ned": sp.vel_ned.tolist(), "acc_ned": sp.acc_ned.tolist(), "yaw_rad": sp.yaw_rad,
                })  # fmt: skip

    async def _operator(self, link: SwarmLink) -> bool:
        """The scripted mission; returns whether it ran to the end."""
        cid = 0

        async def command(kind: CommandKind, **kw: Any) -> dict[int, Ack]:
            nonlocal cid
            cid += 1
            acks = await command_and_collect(
                link, kind, command_id=cid, timeout_s=3.0, retry_s=0.25, **kw
            )
            missing = sorted(set(range(self.cfg.n_drones)) - acks.keys())
            refused = {i: a.reason.name for i, a in acks.items() if not a.accepted}
            self.mission_log.append(
                f"{self.clock.now():7.2f} s {kind.name}: missing {missing} refused {refused}"
            )
            return acks

        async def wait_all(phase: str, timeout_s: float) -> bool:
            deadline = self.clock.now() + timeout_s
            while self.clock.now() < deadline:
                acks = await command(CommandKind.STATUS_REQUEST)
                if len(acks) == self.cfg.n_drones and all(a.phase == phase for a in acks.values()):
                    return True
                await self.clock.sleep(0.5)
            return False

        if not await wait_all("ready", 60.0):
            return False
        await command(CommandKind.TAKEOFF)
        if not await wait_all("hold", 30.0):
            return False
        status = await command(CommandKind.STATUS_REQUEST)
        if len(status) != self.cfg.n_drones or any(a.pos_ned is None for a in status.values()):
            return False
        starts = tuple(status[i].pos_ned for i in range(self.cfg.n_drones))
        speed = self.cfg.formation.speed_mps
        acks = await command(
            CommandKind.FORMATION_START, speed_mps=speed, start_positions_ned=starts
        )
        if len(acks) != self.cfg.n_drones or not all(a.accepted for a in acks.values()):
            return False
        order = self.drones[0].runtime.flight.formation
        duration = order.reference.t_end_s if order is not None else 60.0
        await self.clock.sleep(duration)
        await wait_all("hold", 20.0)
        await command(CommandKind.LAND)
        return await wait_all("landed", 30.0)

    # -- running ---------------------------------------------------------------------------------
    async def run(self) -> SimReport:
        prepare_kernels(self.cfg.n_drones)  # once per machine (disk cache): not the sim's speed
        cv2.setNumThreads(self.cfg.vision.opencv_threads)  # as in flight
        wall0 = time.perf_counter()
        self.drones = [await self._build_drone(i) for i in range(self.cfg.n_drones)]
        cameras = {d.index: d.camera for d in self.drones if d.camera is not None}
        if cameras and self.opts.camera_workers > 0:
            cam = self.cfg.drone(0).camera
            self.camera_pool = CameraPool(
                {i: c.frame_factory for i, c in cameras.items()},
                self.opts.camera_workers,
                image_shape=(cam.height_px, cam.width_px)
                if self.opts.camera == "rendered"
                else None,
                opencv_threads=self.cfg.vision.opencv_threads,
            )
            for c in cameras.values():
                c.pool = self.camera_pool
        try:
            return await self._run(wall0)
        finally:
            if self.camera_pool is not None:
                self.camera_pool.close()

    async def _run(self, wall0: float) -> SimReport:
        if self.opts.log_path is not None:
            self.recorder = FlightRecorder(self.opts.log_path)
            self.recorder.write(
                "/meta",
                0.0,
                {"config": self.cfg.model_dump(mode="json"), "options": self._options()},
            )
            for d in self.drones:
                d.runtime.estimator.on_input = self._input_recorder(d.index)
                d.runtime.state.phase.subscribe(self._phase_recorder(d.index))
        op_codec = SwarmCodec(
            key=self.key,
            swarm_id=self.cfg.swarm.id,
            self_index=OPERATOR,
            n_drones=self.cfg.n_drones,
        )
        op_link = SwarmLink(op_codec, self.operator_radio, self.clock, source="operator")
        world = asyncio.create_task(self._world_loop())
        background = [world, asyncio.create_task(op_link.run())]
        daemons = [asyncio.create_task(d.daemon.run(install_signals=False)) for d in self.drones]
        self.daemon_tasks = daemons
        for fault in self.opts.faults:
            self.hooks.append(fault.hook(self))
        mission = asyncio.create_task(self._operator(op_link))
        while not mission.done() and not world.done() and self.clock.now() < self.opts.max_sim_s:
            await self.clock.advance(1.0)
        completed = mission.done() and not mission.cancelled() and mission.result()
        if not mission.done():
            mission.cancel()
        for d in self.drones:
            d.daemon.stop(force=True)  # the run is over: no landing flown after it
        await self.clock.advance(0.2)
        await asyncio.gather(*daemons, return_exceptions=True)
        for t in background:
            t.cancel()
        await asyncio.gather(*background, mission, return_exceptions=True)
        if self.recorder is not None:
            self.recorder.close()
        if not world.cancelled() and (error := world.exception()) is not None:
            # the simulator itself broke (a fault hook or the world model): no result to report
            raise RuntimeError(f"simulator world loop failed: {error!r}") from error
        faults = [
            f"drone {d.index} {f.task}: {f.message}"
            for d in self.drones
            for f in d.daemon.supervisor.faults
        ]
        phases = [
            [(h.t, h.new.value, h.reason) for h in d.runtime.flight.machine.history]
            for d in self.drones
        ]
        task_cpu: dict[str, float] = {}
        for d in self.drones:
            for name, cpu in d.daemon.supervisor.cpu_seconds().items():
                task_cpu[name] = task_cpu.get(name, 0.0) + cpu
            if d.camera is not None:  # its frames made in the pool count for the camera task
                task_cpu["camera"] = task_cpu.get("camera", 0.0) + d.camera.pool_cpu_s
        return SimReport(
            metrics=self.metrics.summary(),
            sim_seconds=self.clock.now(),
            wall_seconds=time.perf_counter() - wall0,
            completed=bool(completed),
            phases=phases,
            faults=faults,
            options=self._options(),
            trace=self.trace,
            task_cpu_s=task_cpu,
            camera_model_cpu_s=sum(d.camera.cpu_s for d in self.drones if d.camera is not None),
        )

    def _options(self) -> dict[str, Any]:
        o = self.opts
        return {
            "speed_mps": self.cfg.formation.speed_mps, "hold_s": self.cfg.formation.hold_s,
            "vision": self.cfg.vision.mode, "use_uwb": self.cfg.estimator.use_uwb,
            "use_vision": self.cfg.estimator.use_vision, "camera": o.camera, "seed": o.seed,
        }  # fmt: skip

    def _phase_recorder(self, i: int) -> Callable[[PhaseDatum], None]:
        def record(p: PhaseDatum) -> None:
            assert self.recorder is not None
            rec: dict[str, Any] = {"t": p.t, "phase": p.phase, "reason": p.reason}
            if p.formation is not None:
                ref = p.formation.reference
                rec["formation"] = {"t0": p.formation.t0, "starts_ned": ref.starts_ned.tolist(),
                                    "speed_mps": p.formation.speed_mps}  # fmt: skip
            self.recorder.write(f"/phase/{i}", p.t, rec)

        return record

    def _input_recorder(self, i: int) -> Callable[[Any], None]:
        def record(inp: Any) -> None:
            assert self.recorder is not None
            self.recorder.write(f"/estimator_input/{i}", inp.t, estimator_input_record(inp))

        return record


def estimator_input_record(inp: Any) -> dict[str, Any]:
    """An :class:`EstimatorInput` as a JSON record (the replay's input)."""

    def vec(v: Any) -> list[float]:
        return [float(x) for x in np.asarray(v, dtype=np.float64)]

    return {
        "t": inp.t,
        "own_vio": [vec(inp.own_vio[0]), vec(inp.own_vio[1])],
        "peer_vio": {str(j): [vec(p), vec(v)] for j, (p, v) in inp.peer_vio.items()},
        "detections": {str(j): vec(p) for j, p in inp.detections.items()},
        "peer_detections": {str(j): vec(p) for j, p in inp.peer_detections.items()},
        "ranges": {str(j): float(r) for j, r in inp.ranges.items()},
        "detection_sigmas": {str(j): float(s) for j, s in inp.detection_sigmas.items()},
        "detection_times": {str(j): float(s) for j, s in inp.detection_times.items()},
        "peer_detection_times": {str(j): float(s) for j, s in inp.peer_detection_times.items()},
        "peer_vio_times": {str(j): float(s) for j, s in inp.peer_vio_times.items()},
        "own_vio_status": inp.own_vio_status.value,
    }


def run_simulation(
    cfg: SwarmConfig, opts: SimOptions | None = None, *, trace: bool = False
) -> SimReport:
    """Run one simulation to completion (its own event loop)."""
    return asyncio.run(Simulation(cfg, opts, trace=trace).run())
