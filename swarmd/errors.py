"""swarmd's exceptions. Library code raises these; only ``cli.py`` maps them to exit codes."""

from __future__ import annotations


class SwarmdError(Exception):
    """Base of every error swarmd raises on purpose."""


class MissionError(SwarmdError):
    """A mission file is unreadable or invalid; the message names file, drone, segment, field."""


class ConfigError(SwarmdError):
    """A daemon configuration is invalid; the message names the file and the key."""


class UnknownTransportError(SwarmdError):
    """No transport is registered for a URL scheme; the message lists the known schemes."""


class UnknownPluginError(SwarmdError):
    """No vehicle plugin is registered for a URL scheme; the message lists the known schemes."""


class WireError(SwarmdError):
    """A gamma frame could not be decoded or was rejected; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class TransportError(SwarmdError):
    """A transport failed in a way the daemon cannot recover from (fatal)."""


class VehicleError(SwarmdError):
    """The vehicle plugin failed in a way the daemon cannot recover from."""
