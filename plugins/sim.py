"""``sim://``: the simulated vehicle, run inside the daemon in its own coroutine.

The same vehicle model as ``swarmd sim`` (:mod:`swarmd.sim.vehicle`), started hovering at the
trajectory's start pose. It takes setpoints, produces poses at ``rate`` Hz (scaled clock) with
optional Gaussian noise, and applies disturbances scheduled in the URL (times relative to the
start of the mission) or triggered through control (``swarmd ctl disturb stop --for 8``).

    sim://?rate=50&noise=0.0&seed=0&kp=1.5&tau=0.25&vmax=3&amax=4&disturb=stop:11:8

``disturb`` is ``KIND:START:DURATION`` (stop, reverse) or ``push:START:DX,DY,DZ``.
"""

from __future__ import annotations

import asyncio
import math
import random
from collections.abc import AsyncIterator, Mapping
from typing import Any, Self

import numpy as np

from swarmd.errors import UnknownPluginError
from swarmd.plugins.base import PluginQuery, Pose, Setpoint, VehicleContext, VehicleState
from swarmd.sim.vehicle import (
    Disturbance,
    DisturbanceDriver,
    PathHistory,
    VehicleModel,
    VehicleParams,
)

_KEYS = {"rate", "noise", "seed", "kp", "tau", "vmax", "amax", "disturb"}


def parse_disturbance(text: str) -> Disturbance:
    """``stop:11:8``, ``reverse:11:15`` or ``push:11:0.5,0,0`` -> Disturbance."""
    parts = text.split(":")
    try:
        if parts[0] == "push" and len(parts) == 3:
            dx, dy, dz = (float(v) for v in parts[2].split(","))
            return Disturbance("push", float(parts[1]), 0.0, (dx, dy, dz))
        if len(parts) == 3:
            return Disturbance(parts[0], float(parts[1]), float(parts[2]))
    except ValueError as exc:
        raise UnknownPluginError(f"sim:// disturb={text!r}: {exc}") from exc
    raise UnknownPluginError(f"sim:// disturb={text!r}: expected KIND:START:DURATION "
                             "or push:START:DX,DY,DZ")


class SimVehicle:
    """One simulated multirotor (see the module docstring for the URL)."""

    def __init__(self, context: VehicleContext, *, rate: float = 50.0, noise: float = 0.0,
                 seed: int = 0, params: VehicleParams | None = None,
                 disturbances: list[Disturbance] | None = None) -> None:
        if not 1.0 <= rate <= 1000.0:
            raise UnknownPluginError(f"sim:// rate must be within 1..1000 Hz, got {rate!r}")
        if not (math.isfinite(noise) and noise >= 0.0):
            raise UnknownPluginError(f"sim:// noise must be >= 0 m, got {noise!r}")
        self.ctx = context
        self.clock = context.clock
        self.rate = rate
        self.noise = noise
        self._rng = random.Random(seed)
        sx, sy, sz, syaw = context.start
        self.model = VehicleModel(np.array([[sx, sy, sz]], dtype=float), params)
        self.model.yaw[0] = syaw
        self.model.yaw_sp[0] = syaw
        self.state = VehicleState(connected=True, armed=True, mode="sim-offboard",
                                  link_alive=True, flavour="sim")
        self._drivers = [DisturbanceDriver(d) for d in (disturbances or [])]
        self.history = PathHistory()  # the path flown since the mission started
        self._t_start: float | None = None
        self._latest: Pose | None = None
        self._new = asyncio.Event()
        self._closed = False
        self.setpoints = 0

    @classmethod
    def from_url(cls, url: str, context: VehicleContext) -> Self:
        q = PluginQuery(url, _KEYS)
        num = q.num
        d = VehicleParams()
        try:
            params = VehicleParams(kp=num("kp", d.kp), tau_v=num("tau", d.tau_v),
                                   v_max=num("vmax", d.v_max), a_max=num("amax", d.a_max))
        except ValueError as exc:
            raise UnknownPluginError(f"{url}: {exc}") from exc
        try:
            dists = [parse_disturbance(t) for t in q.all("disturb")]
        except ValueError as exc:
            raise UnknownPluginError(f"{url}: {exc}") from exc
        return cls(context, rate=num("rate", 50.0), noise=num("noise", 0.0),
                   seed=int(num("seed", 0)), params=params, disturbances=dists)

    async def __aenter__(self) -> Self:
        self._emit(self.clock.monotonic())
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._closed = True
        self._new.set()

    def _emit(self, now: float) -> None:
        p = self.model.p[0]
        v = self.model.v[0]
        n = self.noise
        g = self._rng.gauss
        self._latest = Pose(float(p[0]) + (g(0.0, n) if n else 0.0),
                            float(p[1]) + (g(0.0, n) if n else 0.0),
                            float(p[2]) + (g(0.0, n) if n else 0.0),
                            float(self.model.yaw[0]), float(v[0]), float(v[1]), float(v[2]), now)
        self._new.set()

    async def run(self) -> None:
        """Advance the physics at ``rate`` Hz on the daemon's clock and publish poses."""
        period = 1.0 / self.rate
        last = self.clock.monotonic()
        deadline = last
        h_max = self.model.params.substep_s
        while not self._closed:
            deadline += period
            now = self.clock.monotonic()
            if deadline < now - 5 * period:  # fell far behind (suspended): do not race
                deadline = now
            await self.clock.sleep_until(deadline)
            now = self.clock.monotonic()
            span = now - last
            n = max(1, math.ceil(span / h_max - 1e-9))
            h = span / n
            for k in range(n):
                self.model.substep(h)
                if self._t_start is not None:
                    t_m = last + (k + 1) * h - self._t_start
                    for drv in self._drivers:
                        drv.apply(self.model, t_m)
                    p = self.model.p[0]
                    self.history.add(t_m, (float(p[0]), float(p[1]), float(p[2])))
            last = now
            self._emit(now)

    async def poses(self) -> AsyncIterator[Pose]:
        while not self._closed:
            await self._new.wait()
            self._new.clear()
            if self._latest is not None and not self._closed:
                yield self._latest

    def send_setpoint(self, sp: Setpoint) -> None:
        self.model.set_setpoint(0, sp.x, sp.y, sp.z, sp.yaw, sp.vx, sp.vy, sp.vz)
        self.setpoints += 1

    def ready_reason(self) -> str | None:
        return None

    def mission_started(self, t_mono: float) -> None:
        self._t_start = t_mono
        self.history = PathHistory()
        for drv in self._drivers:
            drv.history = self.history

    def control(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """``{"op": "disturb", "kind": "stop"|"reverse"|"push", "duration": s, "offset": [..]}``."""
        if request.get("op") != "disturb":
            return {"success": False, "reason": f"sim:// does not know op {request.get('op')!r}"}
        if self._t_start is None:
            return {"success": False, "reason": "the mission has not started"}
        now = self.clock.monotonic() - self._t_start
        try:
            off = request.get("offset", (0.0, 0.0, 0.0))
            dist = Disturbance(str(request.get("kind")), now, float(request.get("duration", 8.0)),
                               (float(off[0]), float(off[1]), float(off[2])))
        except (ValueError, TypeError, IndexError) as exc:
            return {"success": False, "reason": str(exc)}
        drv = DisturbanceDriver(dist)
        drv.history = self.history
        self._drivers.append(drv)
        return {"success": True, "reason": f"{dist.kind} from t={now:.2f} s"}
