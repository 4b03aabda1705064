"""swarmd: closed-loop time coordination for multirotor swarms."""

from __future__ import annotations

__version__ = "0.1.0"
