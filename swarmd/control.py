"""Control: the thesis's start/stop services and status, over a local Unix socket.

Protocol: one JSON object per line, one request and one reply per connection.

    {"op": "start"|"stop", "service": "trajectory"|"consensus", "at": UNIX_TIME (optional)}
    {"op": "status"}
    {"op": "disturb", "kind": "stop"|"reverse"|"push", ...}   (sim:// vehicles only)

A service reply carries the thesis's ``success`` and ``exit_code`` (SUCCESS 0, ESCALATION 1,
ALREADY_DONE 2, FAILURE 3) and a ``reason``. ``swarmd ctl`` exits with the reply's exit code, so
scripts can tell the four apart; it exits 4 when the daemon cannot be reached or the reply is
not understood.

The socket is created owner-only (mode 0600, in a folder the daemon creates with mode 0700 if it
does not exist), so only the daemon's user (and root) can command the drone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import stat
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any

import structlog

from swarmd.core.modes import ExitCode, Service
from swarmd.errors import SwarmdError

log = structlog.get_logger("swarmd.control")

MAX_REQUEST = 4096
EXIT_UNREACHABLE = 4
Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


class ControlError(SwarmdError):
    """A control request is malformed."""


def parse_request(obj: Any) -> dict[str, Any]:
    """Validate a request object; ControlError naming the problem otherwise."""
    if not isinstance(obj, dict):
        raise ControlError("request must be a JSON object")
    op = obj.get("op")
    if op in ("start", "stop"):
        service = obj.get("service")
        if service not in {s.value for s in Service}:
            raise ControlError(f"service must be 'trajectory' or 'consensus', got {service!r}")
        at = obj.get("at")
        if at is not None and (isinstance(at, bool) or not isinstance(at, (int, float))
                               or not math.isfinite(at)):
            raise ControlError(f"'at' must be a finite unix time in seconds, got {at!r}")
        return {"op": op, "service": service, **({"at": float(at)} if at is not None else {})}
    if op in ("status", "disturb"):
        return dict(obj)
    raise ControlError(f"unknown op {op!r} (known: start, stop, status, disturb)")


def failure(reason: str) -> dict[str, Any]:
    return {"success": False, "exit_code": int(ExitCode.FAILURE), "reason": reason}


@contextlib.asynccontextmanager
async def serve_unix(path: Path, handler: Handler) -> AsyncIterator[asyncio.Server]:
    """Serve ``handler`` on an owner-only Unix socket at ``path`` while the context is open."""
    # start-up only, before serving: a blocking stat/mkdir here is fine
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        if stat.S_ISSOCK(path.lstat().st_mode):  # noqa: ASYNC240
            path.unlink()  # noqa: ASYNC240
        else:
            raise SwarmdError(f"{path}: exists and is not a socket; refusing to replace it")

    async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            try:
                line = await asyncio.wait_for(reader.readline(), 5.0)
            except ValueError:  # past the stream limit: LimitOverrunError / ValueError
                line = b"x" * (MAX_REQUEST + 1)
            if len(line) > MAX_REQUEST:
                reply = failure("request too long")
            else:
                try:
                    req = parse_request(json.loads(line))
                except (ValueError, ControlError) as exc:
                    reply = failure(f"bad request: {exc}")
                else:
                    reply = await handler(req)
            writer.write(json.dumps(reply).encode() + b"\n")
            await writer.drain()
        except (TimeoutError, ConnectionError) as exc:
            log.warning("control_client_error", error=str(exc))
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    old = os.umask(0o177)
    try:
        server = await asyncio.start_unix_server(on_client, path=str(path), limit=MAX_REQUEST * 2)
    finally:
        os.umask(old)
    os.chmod(path, 0o600)
    try:
        yield server
    finally:
        server.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(server.wait_closed(), 1.0)
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # noqa: ASYNC240 - shutdown only


async def request(path: str | Path, req: Mapping[str, Any],
                  timeout: float = 5.0  # noqa: ASYNC109 - one deadline per step, not overall
                  ) -> dict[str, Any]:
    """Send one request to a daemon's control socket and return its reply."""
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_unix_connection(str(path)), timeout)
    except (OSError, TimeoutError) as exc:
        raise SwarmdError(f"cannot reach the daemon at {path}: {exc}") from exc
    try:
        writer.write(json.dumps(dict(req)).encode() + b"\n")
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), timeout)
    except (OSError, TimeoutError) as exc:
        raise SwarmdError(f"no reply from the daemon at {path}: {exc}") from exc
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()
    try:
        reply = json.loads(line)
    except ValueError as exc:
        raise SwarmdError(f"unreadable reply from {path}: {line[:100]!r}") from exc
    if not isinstance(reply, dict):
        raise SwarmdError(f"unreadable reply from {path}: {reply!r}")
    return reply
