"""Injected clocks. Everything in the daemon that reads time gets a :class:`Clock`.

A clock can run K times faster than real time (``time_scale``) so a simulated swarm runs faster
than real time with the same code. Scaled wall time is anchored at a shared instant
(``anchor``, unix seconds), so daemons started at different moments with the same scale and
anchor agree on the (scaled) wall time: that is what a swarm-wide start at one time needs.
"""

from __future__ import annotations

import asyncio
import time


class Clock:
    """Monotonic and wall time, both scaled by ``scale`` around a shared wall-clock anchor."""

    def __init__(self, scale: float = 1.0, anchor: float | None = None) -> None:
        if not scale > 0.0:
            raise ValueError(f"time scale must be > 0, got {scale!r}")
        self.scale = scale
        self._mono0 = time.monotonic()
        wall0 = time.time()
        self.anchor = wall0 if anchor is None else anchor
        # scaled wall at start: anchor + (wall0 - anchor) * scale
        self._wall0 = self.anchor + (wall0 - self.anchor) * scale

    def monotonic(self) -> float:
        """Scaled monotonic seconds (only differences are meaningful)."""
        return (time.monotonic() - self._mono0) * self.scale

    def wall(self) -> float:
        """Scaled unix time in seconds."""
        return self._wall0 + (time.monotonic() - self._mono0) * self.scale

    def wall_ns(self) -> int:
        return int(self.wall() * 1e9)

    def to_real_delay(self, scaled_seconds: float) -> float:
        return scaled_seconds / self.scale

    async def sleep_until(self, mono_deadline: float) -> None:
        """Sleep until the scaled monotonic clock reaches ``mono_deadline``."""
        delay = (mono_deadline - self.monotonic()) / self.scale
        if delay > 0.0:
            await asyncio.sleep(delay)

    async def sleep(self, scaled_seconds: float) -> None:
        if scaled_seconds > 0.0:
            await asyncio.sleep(scaled_seconds / self.scale)


class FakeClock(Clock):
    """A clock the test moves by hand (``advance``); sleeping advances it at once."""

    def __init__(self, start_mono: float = 0.0, start_wall: float = 1_700_000_000.0) -> None:
        self.scale = 1.0
        self.anchor = start_wall
        self._mono = start_mono
        self._wall = start_wall

    def monotonic(self) -> float:
        return self._mono

    def wall(self) -> float:
        return self._wall

    def advance(self, seconds: float) -> None:
        self._mono += seconds
        self._wall += seconds

    async def sleep_until(self, mono_deadline: float) -> None:
        if mono_deadline > self._mono:
            self.advance(mono_deadline - self._mono)
        await asyncio.sleep(0)

    async def sleep(self, scaled_seconds: float) -> None:
        self.advance(max(0.0, scaled_seconds))
        await asyncio.sleep(0)
