"""The vehicle plugin interface: pose stream in, setpoint out, vehicle state.

A plugin is chosen by URL scheme (``sim://``, ``mavlink+udp://``, ...) through
:func:`open_vehicle`, which imports only the chosen built-in module; outside packages join
through the entry-point group ``swarmd.plugins``. An implementer writes one class with:

- ``from_url(url, context) -> plugin`` (classmethod): parse the URL (reject unknown query keys
  with a message naming them); ``context`` carries the drone id, the mission's frame and start
  pose, and the daemon's clock.
- ``async with plugin:`` opens the link (socket, serial port, simulated physics) and
  ``__aexit__`` closes it.
- ``async run()``: the plugin's own long-lived work (physics, heartbeats, the setpoint stream,
  reconnection). It runs in the daemon's TaskGroup until cancelled.
- ``poses()``: an async iterator of :class:`Pose` in the mission's frame, as they arrive.
- ``send_setpoint(sp)``: plain function, never blocks: keep the newest setpoint; ``run``
  streams it. It is already bounded by the daemon; plugins bound again where the vehicle has
  its own limits.
- ``state``: a :class:`VehicleState` the tick reads without awaiting.
- ``ready_reason()``: None when the vehicle can be flown by swarmd, else why not (the answer
  to a start request becomes FAILURE with that reason).
- ``mission_started(t_mono)`` / ``control(request)``: optional hooks (sim disturbances).
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator, Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, Self, runtime_checkable
from urllib.parse import parse_qs, urlsplit

from swarmd.clock import Clock
from swarmd.core.safety import Fence
from swarmd.errors import UnknownPluginError
from swarmd.registry import resolve

BUILTIN_PLUGINS: dict[str, str] = {
    "sim": "swarmd.plugins.sim:SimVehicle",
    "mavlink+udp": "swarmd.plugins.mavlink:MavlinkVehicle",
    "mavlink+tcp": "swarmd.plugins.mavlink:MavlinkVehicle",
    "mavlink+serial": "swarmd.plugins.mavlink:MavlinkVehicle",
    "mavros": "swarmd.plugins.mavros:MavrosVehicle",
}
ENTRY_POINT_GROUP = "swarmd.plugins"


class Pose(NamedTuple):
    """A measured pose in the mission's frame, stamped with the daemon's monotonic clock."""

    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float
    vz: float
    t_mono: float


class Setpoint(NamedTuple):
    """Position, velocity feed-forward and yaw for the autopilot, in the mission's frame."""

    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float
    vz: float
    yaw_rate: float


@dataclass
class VehicleState:
    """What the tick and status read about the vehicle, updated by the plugin."""

    connected: bool = False
    armed: bool = False
    mode: str = ""
    link_alive: bool = False
    flavour: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"connected": self.connected, "armed": self.armed, "mode": self.mode,
                "link_alive": self.link_alive, "flavour": self.flavour, **self.extra}


@dataclass(frozen=True)
class VehicleContext:
    """What a plugin learns from the daemon."""

    drone_id: str
    frame: str  # "ENU" or "NED": the mission's frame, which poses and setpoints use
    start: tuple[float, float, float, float]  # the trajectory's start pose (x, y, z, yaw)
    clock: Clock
    options: Mapping[str, Any] = field(default_factory=dict)
    # record(channel, log_time_ns, payload): write to the daemon's MCAP file (e.g. "/mavlink");
    # a no-op when recording is off. Call it from the event loop's thread only.
    record: Callable[[str, int, Mapping[str, Any]], None] = lambda channel, t_ns, payload: None
    # the daemon's setpoint bounds; a plugin that makes setpoints of its own (hold, climb)
    # bounds them with swarmd.core.safety.bound_setpoint too
    fence: Fence = field(default_factory=Fence)


@runtime_checkable
class Vehicle(Protocol):
    state: VehicleState

    @classmethod
    def from_url(cls, url: str, context: VehicleContext) -> Self: ...

    async def __aenter__(self) -> Self: ...

    async def __aexit__(self, *exc: object) -> None: ...

    async def run(self) -> None: ...

    def poses(self) -> AsyncIterator[Pose]: ...

    def send_setpoint(self, sp: Setpoint) -> None: ...

    def ready_reason(self) -> str | None: ...

    def mission_started(self, t_mono: float) -> None: ...

    def control(self, request: Mapping[str, Any]) -> dict[str, Any]: ...


class PluginQuery:
    """A plugin URL split, with its query checked against the keys the plugin knows.

    Every error is an UnknownPluginError that names the URL and the key; the last value of a
    repeated key wins (except through :meth:`all`).
    """

    def __init__(self, url: str, keys: Collection[str]) -> None:
        self.url = url
        self.parts = urlsplit(url)
        self.scheme = self.parts.scheme.lower()
        self.q = parse_qs(self.parts.query, keep_blank_values=True)
        unknown = sorted(set(self.q) - set(keys))
        if unknown:
            raise UnknownPluginError(f"{url}: unknown {self.scheme}:// option(s) "
                                     f"{', '.join(unknown)} (known: {', '.join(sorted(keys))})")

    def __contains__(self, key: object) -> bool:
        return key in self.q

    def last(self, key: str) -> str | None:
        return self.q[key][-1] if key in self.q else None

    def all(self, key: str) -> list[str]:
        return list(self.q.get(key, []))

    def text(self, key: str, default: str) -> str:
        v = self.last(key)
        return default if v is None else v

    def num(self, key: str, default: float, lo: float = -math.inf, hi: float = math.inf
            ) -> float:
        v = self.last(key)
        if v is None:
            return default
        try:
            f = float(v)
        except ValueError:
            raise UnknownPluginError(f"{self.url}: {key}={v!r} is not a number") from None
        if not (math.isfinite(f) and lo <= f <= hi):
            raise UnknownPluginError(f"{self.url}: {key} must be within {lo}..{hi}, got {f}")
        return f

    def integer(self, key: str, default: int) -> int:
        f = self.num(key, default)
        if f != int(f):
            raise UnknownPluginError(f"{self.url}: {key}={self.last(key)!r} is not an integer")
        return int(f)

    def flag(self, key: str, default: bool = False) -> bool:
        v = self.text(key, "true" if default else "false").lower()
        if v in ("1", "true", "yes", "on"):
            return True
        if v in ("0", "false", "no", "off"):
            return False
        raise UnknownPluginError(f"{self.url}: {key}={v!r}: expected true or false")


def open_vehicle(url: str, context: VehicleContext) -> Vehicle:
    """The plugin for ``url``'s scheme, built from the URL."""
    cls: Any = resolve(url, BUILTIN_PLUGINS, ENTRY_POINT_GROUP, UnknownPluginError,
                       "vehicle plugin")
    plugin: Vehicle = cls.from_url(url, context)
    return plugin
