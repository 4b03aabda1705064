"""In-process transport: ``memory://BUS`` (tests, batch simulations).

Every open transport on the same bus name receives every frame the others send, never its own.
Delivery is immediate (in ``send``) unless a delay is asked for. A bus lives as long as it has
members; the name is global to the process (members on another event loop are reached with
``call_soon_threadsafe``), so tests should use unique bus names.

Query keys, all optional, for fault injection:

``loss=P``    drop each delivery (per receiver) with probability P in [0, 1]; counted in
              ``lost`` (see ``describe()``), not in the sender's ``dropped``, because a real
              network loss is not visible to the sender either
``seed=N``    seed of the loss generator (an int), for reproducible runs
``delay=S``   deliver after S seconds (``loop.call_later``), S >= 0

Example: ``memory://swarm?loss=0.1&seed=1&delay=0.02``.
"""

from __future__ import annotations

import math
import random

from swarmd.errors import ConfigError

from .base import (
    DEFAULT_QUEUE_SIZE,
    QueuedTransport,
    TransportContext,
    single,
    split_url,
)

__all__ = ["MemoryTransport"]

_buses: dict[str, list[MemoryTransport]] = {}


class MemoryTransport(QueuedTransport):
    """A member of an in-process bus (see the module docstring)."""

    scheme = "memory"
    _QUERY_KEYS = frozenset({"loss", "seed", "delay"})

    def __init__(
        self,
        bus: str = "default",
        *,
        loss: float = 0.0,
        seed: int | None = None,
        delay: float = 0.0,
        queue_size: int = DEFAULT_QUEUE_SIZE,
    ) -> None:
        super().__init__(queue_size=queue_size)
        if not 0.0 <= loss <= 1.0:
            raise ConfigError(f"memory transport: loss must be in [0, 1], got {loss!r}")
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ConfigError(f"memory transport: delay must be finite and >= 0, got {delay!r}")
        self.bus = bus
        self.loss = loss
        self.delay = delay
        self.seed = seed
        self.lost = 0
        self._rng = random.Random(seed)

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> MemoryTransport:
        parts, query = split_url(url, cls.scheme, cls._QUERY_KEYS)
        bus = (parts.netloc + parts.path).strip("/") or "default"
        kwargs: dict[str, float] = {}
        for key in ("loss", "delay"):
            text = single(query, key, url)
            if text is not None:
                try:
                    kwargs[key] = float(text)
                except ValueError:
                    raise ConfigError(
                        f"transport URL {url!r}: {key}={text!r} is not a number"
                    ) from None
        seed_text = single(query, "seed", url)
        seed: int | None = None
        if seed_text is not None:
            try:
                seed = int(seed_text)
            except ValueError:
                raise ConfigError(
                    f"transport URL {url!r}: seed={seed_text!r} is not an int"
                ) from None
        try:
            return cls(bus, seed=seed, queue_size=context.queue_size, **kwargs)
        except ConfigError as exc:
            raise ConfigError(f"transport URL {url!r}: {exc}") from None

    async def _open(self) -> None:
        _buses.setdefault(self.bus, []).append(self)

    async def _close(self) -> None:
        members = _buses.get(self.bus)
        if members is not None and self in members:
            members.remove(self)
            if not members:
                del _buses[self.bus]

    def _send(self, frame: bytes) -> bool:
        frame = bytes(frame)
        loop = self._loop
        assert loop is not None
        loss = self.loss
        delay = self.delay
        for member in _buses.get(self.bus, ()):
            if member is self:
                continue
            if loss and self._rng.random() < loss:
                self.lost += 1
                continue
            same_loop = member._loop is loop
            if delay:
                deliver = member._deliver if same_loop else member._deliver_threadsafe
                loop.call_later(delay, deliver, frame)
            elif same_loop:
                member._deliver(frame)
            else:
                member._deliver_threadsafe(frame)
        return True

    def _describe(self) -> dict[str, object]:
        return {
            "bus": self.bus,
            "members": len(_buses.get(self.bus, ())),
            "loss": self.loss,
            "delay": self.delay,
            "lost": self.lost,
        }
