"""Where log events go besides stderr: a list of sinks the daemon's recorder joins.

``cli.configure_logging`` puts :func:`forward_to_sinks` in the structlog chain once; a daemon
appends its recorder's processor to :data:`SINKS` while it runs, so every log event is also in
the MCAP file.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, MutableMapping
from typing import Any

Sink = Callable[[Any, str, MutableMapping[str, Any]], MutableMapping[str, Any]]
SINKS: list[Sink] = []


def forward_to_sinks(logger: Any, method_name: str, event_dict: MutableMapping[str, Any]
                     ) -> MutableMapping[str, Any]:
    """A structlog processor: hand the event to every sink; never fails the log call."""
    for sink in SINKS:
        with contextlib.suppress(Exception):  # logging must never raise into the caller
            sink(logger, method_name, event_dict)
    return event_dict
