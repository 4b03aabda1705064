"""The daemon: one per drone, its coroutines in one TaskGroup (DESIGN.md "The coroutines").

    position intake   vehicle.poses()  -> latest pose
    gamma intake      transport        -> decode, validate -> neighbour table
    tick              absolute deadlines: latest pose + fresh neighbours -> law -> setpoint, gamma
    setpoint output   bounded setpoint -> vehicle.send_setpoint    (inline in the tick: the
    gamma output      newest gamma     -> encode -> transport.send  plugin/transport streams it)
    control           Unix socket      -> mode machine -> reply
    recorder          every one of the above -> MCAP, flushed at least every second
    vehicle           the plugin's own work (physics, heartbeats, reconnection)

The tick never awaits I/O: intake tasks only replace "latest" values, and both outputs are
plain non-blocking calls by contract (the plugin keeps its own stream alive, the transport
queues). Measured here, each extra event-loop iteration costs 50-150 us of CPU, so the tick
does its outputs in its own iteration rather than waking two more tasks. A slow or dead
transport or vehicle degrades (neighbours expire, the pose goes stale) but never stalls the
tick. SIGTERM/SIGINT set the stop event; cancellation does the rest,
the MCAP file is finished under a timeout, and a second signal exits at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

from swarmd import __version__
from swarmd.clock import Clock
from swarmd.config import Config, config_to_toml
from swarmd.control import failure, serve_unix
from swarmd.core.law import Gains, LawState, initial_state, step
from swarmd.core.mission import Mission, load_mission
from swarmd.core.modes import ExitCode, Mode, Reply, Service, request
from swarmd.core.neighbours import ACCEPTED, NeighbourEvent, NeighbourTable
from swarmd.core.safety import Fence, bound_setpoint
from swarmd.errors import ConfigError, WireError
from swarmd.logsink import SINKS
from swarmd.plugins.base import Pose, Setpoint, Vehicle, VehicleContext, open_vehicle
from swarmd.recorder import Recorder, structlog_to_recorder
from swarmd.sdnotify import Notifier
from swarmd.transports.base import Transport, TransportContext, open_transport
from swarmd.wire import Codec, GammaMessage, load_key

log = structlog.get_logger("swarmd.daemon")

LATE_FRACTION = 0.25  # a tick more than this fraction of a period late counts as late
STATUS_INTERVAL_S = 1.0
CLOSE_TIMEOUT_S = 5.0


class ShutdownRequested(Exception):
    """Raised inside the TaskGroup when a stop signal arrived."""


@dataclass
class TickStats:
    ticks: int = 0
    late: int = 0
    skipped: int = 0
    max_lateness_s: float = 0.0
    last_lateness_s: float = 0.0


@dataclass
class Counters:
    rx_frames: int = 0
    rx_accepted: int = 0
    tx_frames: int = 0
    poses: int = 0
    setpoints: int = 0
    bounded: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


def law_gains(cfg: Config) -> Gains:
    law = cfg.law

    def opt(v: float) -> float | None:
        return v if math.isfinite(v) else None

    return Gains(a=law.a, b=law.b, k_alpha=law.k_alpha, eps=law.eps, gamma_dot_d=law.gamma_dot_d,
                 gamma_dot_min=opt(law.gamma_dot_min), gamma_dot_max=opt(law.gamma_dot_max),
                 gamma_ddot_max=opt(law.gamma_ddot_max))


def recording_path(cfg: Config, clock: Clock) -> Path:
    """The MCAP path of this run; never an existing file (a -N suffix is added)."""
    start = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.wall()))
    path = cfg.resolve_path(cfg.recording.path.replace("{start}", start))
    n = 1
    candidate = path
    while candidate.exists():
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        n += 1
    return candidate


class Daemon:
    """One drone's daemon. ``run()`` returns when stopped; everything it opens it closes."""

    def __init__(self, cfg: Config, *, mission: Mission | None = None,
                 clock: Clock | None = None, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        # systemd's sd_notify (READY, WATCHDOG from the tick, STATUS, STOPPING); None when
        # NOTIFY_SOCKET is unset, so the tick pays one attribute test
        sd = notifier if notifier is not None else Notifier()
        self.sd: Notifier | None = sd if sd.enabled else None
        self.clock = clock or Clock(cfg.tick.time_scale, cfg.tick.time_anchor or None)
        mpath = cfg.resolve_path(cfg.drone.mission)
        self.mission = mission or load_mission(mpath)
        self.plan = self.mission.drone(cfg.drone.id)
        self.traj = self.plan.trajectory
        self.mission_id = cfg.drone.mission_id or self.mission.name or mpath.stem
        roster = frozenset(cfg.transport.roster or self.mission.ids)
        if cfg.drone.id not in roster:
            roster = roster | {cfg.drone.id}
        key = load_key(cfg.resolve_path(cfg.transport.key_file)) if cfg.transport.key_file \
            else None
        self.codec = Codec(cfg.drone.id, self.mission_id, key=key, roster=roster)
        allowed = frozenset(cfg.transport.neighbours) if cfg.transport.neighbours else None
        self.table = NeighbourTable(cfg.neighbours.expiry_s, predict=cfg.neighbours.predict,
                                    allowed=allowed)
        self.gains = law_gains(cfg)
        self.period = 1.0 / cfg.tick.rate_hz
        self.lead_s = cfg.tick.lead_ticks * self.period
        self.epoch = time.time_ns()
        self.seq = 0
        self.mode = Mode.IDLE
        self.state: LawState = initial_state(self.gains)
        self.last_step: float | None = None
        self.pose: Pose | None = None
        self.setpoint: Setpoint | None = None
        self.hold: Setpoint | None = None
        self.pending: tuple[Service, float, str] | None = None
        self.arrived_wall: float | None = None
        self.tick_stats = TickStats()
        self.counters = Counters()
        self.stop = asyncio.Event()
        self._signals = 0
        self.transport: Transport | None = None
        self.vehicle: Vehicle | None = None
        self.recorder: Recorder | None = None
        self.ready = asyncio.Event()
        self.frame_id = self.mission.frame.lower()
        sf = cfg.safety
        g = sf.geofence
        inf = math.inf
        self.fence = Fence(lo=(g[0], g[1], g[2]) if g else (-inf, -inf, -inf),
                           hi=(g[3], g[4], g[5]) if g else (inf, inf, inf),
                           max_step_m=sf.max_step_m, max_speed=sf.max_speed)
        self.socket_path = cfg.resolve_path(cfg.control.socket)
        self._autostart_done = not cfg.control.autostart

    # ----------------------------------------------------------------- recording helpers
    def _rec(self, channel: str, payload: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.record(channel, self.clock.wall_ns(), payload)

    def _rec_plugin(self, channel: str, t_ns: int, payload: Any) -> None:
        if self.recorder is not None:
            self.recorder.record(channel, t_ns, payload)

    def _hook_transport(self, transport: Transport) -> None:
        """Optional transport hooks: peer liveliness (Zenoh) and remote control (queryables).

        A transport that can tell when a peer appears or goes away offers
        ``set_peer_listener(callback(peer: str, alive: bool))``: a peer gone drops it from the
        neighbour table at once (the gamma expiry stays the rule; this is a faster signal).
        One that can carry control requests offers ``set_control_handler(handler)`` with the
        same async handler as the Unix socket.
        """
        listen = getattr(transport, "set_peer_listener", None)
        if callable(listen):
            listen(self._peer_liveliness)
        ctl = getattr(transport, "set_control_handler", None)
        if callable(ctl):
            scheme = self.cfg.transport.url.partition("://")[0]

            async def remote(req: dict[str, Any]) -> dict[str, Any]:
                return await self.handle(req, source=scheme)

            ctl(remote)

    def _peer_liveliness(self, peer: str, alive: bool) -> None:
        now = self.clock.monotonic()
        log.info("peer_liveliness", peer=peer, alive=alive)
        self._rec("/neighbours", {"event": "alive" if alive else "gone", "peer": peer,
                                  "epoch": 0, "gamma": 0.0, "age_s": 0.0, "mono": now})
        if not alive:
            ev = self.table.drop(peer)
            if ev is not None:
                self._rec_event(ev, now)

    def _rec_event(self, ev: NeighbourEvent, now: float) -> None:
        log.info("neighbour_" + ev.kind, peer=ev.peer, gamma=round(ev.gamma, 3),
                 age_s=round(ev.age_s, 3))
        self._rec("/neighbours", {"event": ev.kind, "peer": ev.peer, "epoch": ev.epoch,
                                  "gamma": ev.gamma, "age_s": ev.age_s, "mono": now})

    def _rec_control(self, op: str, service: str, at: float | None, reply: dict[str, Any],
                     source: str) -> None:
        self._rec("/control", {"request": {"service": service, "cmd": op, "at": at},
                               "reply": {"success": bool(reply.get("success")),
                                         "exit_code": int(reply.get("exit_code", 3)),
                                         "reason": str(reply.get("reason", ""))},
                               "source": source})

    def _set_mode(self, mode: Mode, reason: str) -> None:
        if mode is self.mode:
            return
        prev = self.mode
        self.mode = mode
        log.info("mode_changed", mode=mode.label, previous=prev.label, reason=reason,
                 gamma=round(self.state.gamma, 3))
        self._rec("/mode", {"mode": mode.label, "previous": prev.label, "reason": reason,
                            "gamma": self.state.gamma})

    # ----------------------------------------------------------------- control
    def _start_failure(self, service: Service) -> str | None:
        now = self.clock.monotonic()
        if self.pose is None:
            return "no position from the vehicle yet"
        age = now - self.pose.t_mono
        if age > self.cfg.vehicle.pose_timeout_s:
            return (f"the last position is {age:.2f} s old "
                    f"(limit {self.cfg.vehicle.pose_timeout_s} s)")
        if self.vehicle is not None:
            why = self.vehicle.ready_reason()
            if why:
                return f"vehicle not ready: {why}"
        if self.mode is Mode.IDLE:
            s = self.traj.start
            dist = math.dist((self.pose.x, self.pose.y, self.pose.z), (s.x, s.y, s.z))
            limit = self.cfg.safety.max_start_distance_m
            if dist > limit:
                return (f"the drone is {dist:.2f} m from its trajectory's start "
                        f"(limit safety.max_start_distance_m = {limit} m)")
        return None

    def apply(self, service: Service, start: bool, source: str) -> Reply:
        """Apply one service call now (used by control and by scheduled starts)."""
        fail = self._start_failure(service) if start else None
        if not start and self.pending is not None and self.mode is Mode.IDLE:
            self.pending = None
            return Reply(True, ExitCode.SUCCESS, Mode.IDLE, "cancelled the scheduled start")
        reply = request(self.mode, service, start, fail)
        if reply.restart:
            self.state = initial_state(self.gains)
            self.last_step = None
            self.arrived_wall = None
            if self.vehicle is not None:
                self.vehicle.mission_started(self.clock.monotonic())
        if not start:
            self.pending = None
        self._set_mode(reply.mode, f"{'start' if start else 'stop'} {service.value} ({source})")
        return reply

    async def handle(self, req: dict[str, Any], source: str = "socket") -> dict[str, Any]:
        """The control handler: start/stop/status/disturb; ``source`` says who asked."""
        op = req["op"]
        if op == "status":
            return self.status()
        if op == "disturb":
            if self.vehicle is None:
                return failure("no vehicle")
            out: dict[str, Any] = self.vehicle.control(req)
            out.setdefault("exit_code", int(ExitCode.SUCCESS if out.get("success")
                                            else ExitCode.FAILURE))
            self._rec_control("disturb", str(req.get("kind")), None, out, source)
            return out
        service = Service(req["service"])
        start = op == "start"
        at = req.get("at")
        if start and at is not None and at > self.clock.wall():
            fail = self._start_failure(service)
            if fail:
                out = failure(fail)
            else:
                self.pending = (service, float(at), "scheduled")
                out = {"success": True, "exit_code": int(ExitCode.SUCCESS),
                       "reason": f"{service.value} scheduled at {at:.3f}", "mode": self.mode.label}
        else:
            rep = self.apply(service, start, source)
            out = {"success": rep.success, "exit_code": int(rep.exit_code), "reason": rep.reason,
                   "mode": rep.mode.label}
        log.info("control_request", op=op, service=service.value, at=at, **out)
        self._rec_control(op, service.value, at, out, source)
        return out

    def status(self) -> dict[str, Any]:
        now = self.clock.monotonic()
        tx = self.transport.stats.as_dict() if self.transport is not None else {}
        return {
            "success": True, "exit_code": int(ExitCode.SUCCESS),
            "drone": self.cfg.drone.id, "mission": self.mission_id, "version": __version__,
            "mode": self.mode.label, "gamma": self.state.gamma,
            "gamma_dot": self.state.gamma_dot, "gamma_ddot": self.state.gamma_ddot,
            "mission_duration_s": self.traj.duration, "arrived_wall": self.arrived_wall,
            "pending_start": None if self.pending is None else
            {"service": self.pending[0].value, "at": self.pending[1]},
            "neighbours": self.table.snapshot(now),
            "pose_age_s": None if self.pose is None else now - self.pose.t_mono,
            "vehicle": self.vehicle.state.as_dict() if self.vehicle is not None else {},
            "transport": tx,
            "ticks": {"count": self.tick_stats.ticks, "late": self.tick_stats.late,
                      "skipped": self.tick_stats.skipped,
                      "max_lateness_s": self.tick_stats.max_lateness_s},
            "counters": {"rx_frames": self.counters.rx_frames,
                         "rx_accepted": self.counters.rx_accepted,
                         "tx_frames": self.counters.tx_frames, "poses": self.counters.poses,
                         "setpoints": self.counters.setpoints,
                         "bounded_setpoints": self.counters.bounded,
                         "rejected": dict(self.counters.rejected)},
            "time_scale": self.clock.scale,
        }

    # ----------------------------------------------------------------- the tick
    def tick(self, now: float, lateness: float) -> None:
        """One tick; synchronous, never awaits."""
        gammas, events = self.table.collect(now)
        for ev in events:
            self._rec_event(ev, now)
        if self.pending is not None and self.clock.wall() >= self.pending[1]:
            service, _, source = self.pending
            self.pending = None
            rep = self.apply(service, True, source)
            self._rec_control("start", service.value, None,
                              {"success": rep.success, "exit_code": int(rep.exit_code),
                               "reason": rep.reason}, source)
        if not self._autostart_done and self.pose is not None:
            self._autostart()
        mode = self.mode
        st = self.state
        alpha = nterm = ex = ey = ez = ep = 0.0
        if mode is not Mode.IDLE and self.pose is not None:
            dt = 0.0 if self.last_step is None else now - self.last_step
            self.last_step = now
            p = self.pose
            # refer the measured position to the tick instant, as the neighbours' gamma is
            age = now - p.t_mono
            if not 0.0 <= age <= self.cfg.vehicle.pose_timeout_s:
                age = 0.0
            r = step(self.traj, st, self.gains, dt, p.x + p.vx * age, p.y + p.vy * age,
                     p.z + p.vz * age, gammas, mode is Mode.CONSENSUS, self.lead_s)
            self.state = st = r.state
            alpha, nterm, ex, ey, ez, ep = r.alpha, r.neighbour_term, r.ex, r.ey, r.ez, r.e_p
            self._send_setpoint(Setpoint(r.x, r.y, r.z, r.yaw, r.vx, r.vy, r.vz, r.yaw_rate))
            if mode is Mode.CONSENSUS:
                self.seq += 1
                self._send_gamma(GammaMessage(self.cfg.drone.id, self.mission_id, self.epoch,
                                              self.seq, self.clock.wall(), st.gamma,
                                              st.gamma_dot, int(mode)))
            if r.done:
                self.arrived_wall = self.clock.wall()
                self.hold = Setpoint(r.x, r.y, r.z, r.yaw, 0.0, 0.0, 0.0, 0.0)
                self._set_mode(Mode.IDLE, "mission accomplished")
                log.info("mission_accomplished", gamma=st.gamma)
                if self.cfg.safety.exit_when_done:
                    asyncio.get_running_loop().call_later(
                        self.clock.to_real_delay(1.0), self.stop.set)
        elif self.hold is not None:
            self._send_setpoint(self.hold)
        if self.sd is not None:
            self.sd.watchdog()  # from the tick: a stalled tick stops the pings
        ts = self.tick_stats
        ts.ticks += 1
        ts.last_lateness_s = lateness
        if lateness > ts.max_lateness_s:
            ts.max_lateness_s = lateness
        late = lateness > LATE_FRACTION * self.period
        if late:
            ts.late += 1
        rec = self.recorder
        if rec is not None:
            rec.tick(self.clock.wall_ns(), ts.ticks, now, st.gamma, st.gamma_dot, st.gamma_ddot,
                     alpha, nterm, ep, ex, ey, ez, lateness, late, ts.skipped, int(mode),
                     len(gammas))

    def _autostart(self) -> None:
        self._autostart_done = True
        service = Service(self.cfg.control.autostart)
        at = self.cfg.control.autostart_at
        if at and at > self.clock.wall():
            self.pending = (service, at, "autostart")
            log.info("autostart_scheduled", service=service.value, at=at)
        else:
            r = self.apply(service, True, "autostart")
            if not r.success:
                log.error("autostart_failed", reason=r.reason)

    async def _tick_loop(self) -> None:
        period = self.period
        clock = self.clock
        t0 = clock.monotonic()
        k = 0
        while True:
            deadline = t0 + k * period
            await clock.sleep_until(deadline)
            now = clock.monotonic()
            lateness = now - deadline
            if lateness >= period:
                missed = int(lateness // period)
                k += missed
                self.tick_stats.skipped += missed
                lateness -= missed * period
                log.warning("ticks_skipped", count=missed)
            self.tick(now, lateness)
            k += 1

    # ----------------------------------------------------------------- I/O coroutines
    async def _position_intake(self, vehicle: Vehicle) -> None:
        async for pose in vehicle.poses():
            self.pose = pose
            self.counters.poses += 1
            rec = self.recorder
            if rec is not None:
                rec.pose(self.clock.wall_ns(), pose.x, pose.y, pose.z, pose.yaw, self.frame_id)

    async def _gamma_intake(self, transport: Transport) -> None:
        codec = self.codec
        clock = self.clock
        c = self.counters
        async for frame in transport:
            now = clock.monotonic()
            c.rx_frames += 1
            try:
                msg = codec.decode(frame)
            except WireError as exc:
                c.reject(exc.reason)
                self._rec("/rejected", {"reason": exc.reason, "size": len(frame),
                                        "source": "transport"})
                continue
            reason, ev = self.table.update(msg.sender, msg.epoch, msg.seq, msg.gamma,
                                           msg.gamma_dot, now, msg.sent_at, msg.mode)
            if reason == ACCEPTED:
                c.rx_accepted += 1
            else:
                c.reject(reason)
            rec = self.recorder
            if rec is not None:
                wall_ns = clock.wall_ns()
                rec.gamma_rx(wall_ns, msg.sender, msg.epoch, msg.seq, msg.sent_at, msg.gamma,
                             msg.gamma_dot, int(msg.mode), now, wall_ns * 1e-9 - msg.sent_at,
                             reason == ACCEPTED, reason)
            if ev is not None:
                self._rec_event(ev, now)

    # Setpoint output and gamma output run inline from the tick: vehicle.send_setpoint and
    # transport.send are plain non-blocking functions by contract (they only hand the data on),
    # and a task per output cost two extra event-loop iterations per tick, each an epoll call
    # that costs ~50-150 us of CPU on these machines (bench/bench_loop.py).
    def _send_setpoint(self, sp: Setpoint) -> None:
        vehicle = self.vehicle
        if vehicle is None:
            return
        pose = self.pose
        b = bound_setpoint(sp.x, sp.y, sp.z, sp.vx, sp.vy, sp.vz, self.fence,
                           None if pose is None else (pose.x, pose.y, pose.z))
        if b.bounded:
            sp = Setpoint(b.x, b.y, b.z, sp.yaw, b.vx, b.vy, b.vz, sp.yaw_rate)
            self.counters.bounded += 1
        self.setpoint = sp
        vehicle.send_setpoint(sp)
        self.counters.setpoints += 1
        rec = self.recorder
        if rec is not None:
            rec.setpoint(self.clock.wall_ns(), sp.x, sp.y, sp.z, sp.yaw, sp.vx, sp.vy, sp.vz,
                         sp.yaw_rate, b.bounded, b.reason, self.frame_id)

    def _send_gamma(self, msg: GammaMessage) -> None:
        transport = self.transport
        if transport is None:
            return
        try:
            frame = self.codec.encode(msg)
        except WireError as exc:  # a non-finite or out-of-range gamma: never send it
            self.counters.reject("tx_" + exc.reason)
            log.error("gamma_not_sent", reason=exc.reason, gamma=msg.gamma)
            return
        transport.send(frame)
        self.counters.tx_frames += 1
        rec = self.recorder
        if rec is not None:
            rec.gamma_tx(self.clock.wall_ns(), msg.sender, msg.mission, msg.epoch, msg.seq,
                         msg.sent_at, msg.gamma, msg.gamma_dot, msg.mode)

    async def _status_loop(self) -> None:
        while True:
            await self.clock.sleep(STATUS_INTERVAL_S)
            tx = self.transport.stats if self.transport is not None else None
            self._rec("/status", {
                "sent": tx.sent if tx else 0, "received": tx.received if tx else 0,
                "dropped": tx.dropped if tx else 0, "rejected": dict(self.counters.rejected),
                "late_ticks": self.tick_stats.late, "skipped_ticks": self.tick_stats.skipped})
            if self.vehicle is not None:
                age = None if self.pose is None else self.clock.monotonic() - self.pose.t_mono
                vs = self.vehicle.state
                self._rec("/vehicle", {"connected": vs.connected, "armed": vs.armed,
                                       "mode": vs.mode, "link_alive": vs.link_alive,
                                       "pose_age_s": age, "flavour": vs.flavour})
            if self.sd is not None:
                self.sd.status(self._sd_status())

    def _sd_status(self) -> str:
        ts = self.tick_stats
        return (f"mode {self.mode.label} gamma {self.state.gamma:.2f}/{self.traj.duration:.2f} s"
                f" neighbours {len(self.table.snapshot(self.clock.monotonic()))}"
                f" ticks {ts.ticks} late {ts.late} skipped {ts.skipped}")

    async def _wait_stop(self) -> None:
        await self.stop.wait()
        raise ShutdownRequested

    # ----------------------------------------------------------------- life cycle
    def _on_signal(self, signum: int) -> None:
        self._signals += 1
        if self._signals > 1:
            log.warning("second_signal_exit_now", signal=signum)
            os._exit(1)
        log.info("stop_requested", signal=signal.Signals(signum).name)
        self.stop.set()

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig)

    def _metadata(self) -> dict[str, str]:
        return {"drone_id": self.cfg.drone.id, "mission": self.mission_id,
                "mission_file": str(self.cfg.resolve_path(self.cfg.drone.mission)),
                "software_version": __version__, "epoch": str(self.epoch),
                "frame": self.mission.frame, "rate_hz": repr(self.cfg.tick.rate_hz),
                "time_scale": repr(self.clock.scale), "config": config_to_toml(self.cfg)}

    async def run(self) -> int:
        """Run until stopped; returns the exit status (0 after a clean stop)."""
        cfg = self.cfg
        structlog.contextvars.bind_contextvars(drone_id=cfg.drone.id)
        tctx = TransportContext(drone_id=cfg.drone.id, mission_id=self.mission_id)
        transport = open_transport(cfg.transport.url, tctx)
        if cfg.recording.enabled:
            path = recording_path(cfg, self.clock)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.recorder = Recorder(path, metadata=self._metadata(),
                                     flush_interval_s=cfg.recording.flush_interval_s,
                                     clock_ns=self.clock.wall_ns)
            log.info("recording", path=str(path))
        s = self.traj.start
        vctx = VehicleContext(drone_id=cfg.drone.id, frame=self.mission.frame,
                              start=(s.x, s.y, s.z, s.yaw), clock=self.clock,
                              record=self._rec_plugin, fence=self.fence)
        vehicle = open_vehicle(cfg.vehicle.url, vctx)
        self._hook_transport(transport)
        sink = structlog_to_recorder(self.recorder) if self.recorder is not None else None
        if sink is not None:
            SINKS.append(sink)
        try:
            async with contextlib.AsyncExitStack() as stack:
                self.transport = await stack.enter_async_context(transport)
                self.vehicle = await stack.enter_async_context(vehicle)
                await stack.enter_async_context(serve_unix(self.socket_path, self.handle))
                log.info("daemon_ready", transport=transport.describe(),
                         socket=str(self.socket_path), mission=self.mission_id,
                         duration_s=self.traj.duration, rate_hz=cfg.tick.rate_hz,
                         time_scale=self.clock.scale)
                self.ready.set()
                if self.sd is not None:
                    self.sd.ready(self._sd_status())
                try:
                    async with asyncio.TaskGroup() as tg:
                        tg.create_task(self._wait_stop(), name="shutdown")
                        tg.create_task(vehicle.run(), name="vehicle")
                        tg.create_task(self._position_intake(vehicle), name="position_intake")
                        tg.create_task(self._gamma_intake(transport), name="gamma_intake")
                        tg.create_task(self._tick_loop(), name="tick")
                        tg.create_task(self._status_loop(), name="status")
                        if self.recorder is not None:
                            tg.create_task(self.recorder.run(self.stop), name="recorder")
                except* ShutdownRequested:
                    log.info("shutdown", mode=self.mode.label, gamma=round(self.state.gamma, 3))
        finally:
            if self.sd is not None:
                self.sd.stopping(f"stopping: {self._sd_status()}")
                self.sd.close()
            if sink is not None:
                SINKS.remove(sink)
            if self.recorder is not None:
                rec = self.recorder
                try:
                    async with asyncio.timeout(CLOSE_TIMEOUT_S):
                        await asyncio.to_thread(rec.close)
                except TimeoutError:
                    log.error("recorder_close_timeout")
                self.recorder = None
        log.info("shutdown_complete")
        return 0


def check_config(cfg: Config) -> None:
    """Refuse to start on a config whose files do not load (names the key and the file)."""
    mpath = cfg.resolve_path(cfg.drone.mission)
    try:
        mission = load_mission(mpath)
        mission.drone(cfg.drone.id)
    except Exception as exc:
        raise ConfigError(f"{cfg.source}: drone.mission: {exc}") from exc
