"""``swarmd ctl --zenoh``: the control services over Zenoh queries, for one drone or the swarm.

A query on ``<prefix>/<mission>/ctl/<drone>/<op>[/<arg>]`` (payload: a JSON object with the
request's other fields, e.g. ``{"at": 1700000000.0}``) reaches that drone's queryable; with
``<drone>`` = ``*`` it reaches every drone of the mission, and each replies with its own JSON
reply (the Unix socket's, plus ``"drone"``). The exit status is the worst exit code replied
(0 SUCCESS < 1 ESCALATION < 2 ALREADY_DONE < 3 FAILURE), or 4 when no drone (or fewer than
``--expect``) answered.

With ``--expect N``, a start is sent only once N drones answer a status query (retried for up
to ``--timeout`` seconds). A swarm-wide start (``start ... --at T`` to several drones) is all or
nothing: if some drone refuses, the drones that accepted are sent ``stop`` for the same
service, which cancels their scheduled start, and the command fails.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from swarmd.control import EXIT_UNREACHABLE
from swarmd.errors import ConfigError, SwarmdError

from .zenoh_config import ZenohOptions, check_chunk, control_key, parse_url, session_config

__all__ = ["client_options", "main", "query_control", "worst_exit_code"]

WORST = 3  # FAILURE


def client_options(target: str) -> ZenohOptions:
    """Options for a control client: a ``zenoh://`` URL, or endpoints ``tcp/HOST:PORT,...``.

    Given endpoints, the client opens a Zenoh session in client mode connected to them (a drone
    or a router), listening nowhere; a URL is used as given (``mode=client`` by default).
    """
    if target.startswith("zenoh://"):
        opts = parse_url(target)
        return replace(opts, mode=opts.mode or "client",
                       listen=opts.listen if opts.listen is not None else ())
    endpoints = [e.strip() for e in target.split(",") if e.strip()]
    if not endpoints:
        raise ConfigError("--zenoh: give a zenoh:// URL or endpoints like tcp/127.0.0.1:7447")
    query = "&".join(f"connect={e}" for e in endpoints)
    return client_options(f"zenoh://?mode=client&{query}")


def _query(opts: ZenohOptions, key: str, payload: bytes, timeout: float) -> list[dict[str, Any]]:
    """Open a session, query ``key``, gather every reply (blocking: run it in a thread)."""
    import zenoh

    config = session_config(opts, zenoh)
    try:
        session: Any = zenoh.open(config)  # Any: the stubs leave close() untyped
    except zenoh.ZError as exc:
        raise SwarmdError(f"zenoh: cannot open a session: {exc}") from None
    replies: list[dict[str, Any]] = []
    try:
        answers = session.get(
            key,
            payload=payload or None,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        for answer in answers:
            sample = answer.ok
            if sample is None:
                continue
            try:
                reply = json.loads(sample.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(reply, dict):
                replies.append(reply)
    finally:
        session.close()
    return replies


async def query_control(
    opts: ZenohOptions,
    mission: str,
    request: dict[str, Any],
    drone: str = "*",
    timeout: float = 5.0,  # noqa: ASYNC109 - the Zenoh query's own timeout
) -> list[dict[str, Any]]:
    """Send one control request over Zenoh; the replies of the drones that answered."""
    check_chunk(mission, "mission id")
    if drone != "*":
        check_chunk(drone, "drone id")
    req = dict(request)
    op = req.pop("op")
    args = [op]
    if op in ("start", "stop"):
        args.append(req.pop("service"))
    elif op == "disturb":
        args.append(req.pop("kind"))
    key = control_key(opts.prefix, mission, drone, *args)
    payload = json.dumps(req).encode() if req else b""
    replies = await asyncio.to_thread(_query, opts, key, payload, timeout)
    return sorted(replies, key=lambda r: str(r.get("drone", "")))


def worst_exit_code(replies: Sequence[dict[str, Any]]) -> int:
    """The highest exit code of ``replies`` (an unreadable one counts as FAILURE)."""
    worst = 0
    for r in replies:
        code = r.get("exit_code")
        if not isinstance(code, int) or isinstance(code, bool) or not 0 <= code <= 3:
            code = WORST
        worst = max(worst, code)
    return worst


def _print(replies: Sequence[dict[str, Any]], as_json: bool) -> None:
    if as_json:
        print(json.dumps(list(replies), indent=2))
        return
    for r in replies:
        if "mode" in r and "gamma" in r:  # a status
            print(f"{r.get('drone')}: mode {r.get('mode')}  gamma {r.get('gamma', 0):.3f}  "
                  f"neighbours {[n.get('peer') for n in r.get('neighbours', [])]}")
        else:
            ok = "ok" if r.get("success") else "FAILED"
            print(f"{r.get('drone')}: {ok}: exit_code {r.get('exit_code')} {r.get('reason', '')}")


async def _run(opts: ZenohOptions, mission: str, drone: str, req: dict[str, Any],
               expect: int | None, wait_s: float, as_json: bool) -> int:
    many = drone == "*"
    if many and expect is not None and req["op"] == "start":
        deadline = time.monotonic() + wait_s
        while True:  # drones still connecting (Zenoh retries a connect) answer a moment later
            present = await query_control(opts, mission, {"op": "status"}, drone, wait_s)
            if len(present) >= expect or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.2)
        if len(present) < expect:
            names = ", ".join(str(r.get("drone")) for r in present) or "none"
            print(f"swarmd ctl: {len(present)} of {expect} drones answered ({names}); "
                  "nothing started", file=sys.stderr)
            return EXIT_UNREACHABLE
    replies = await query_control(opts, mission, req, drone, wait_s)
    _print(replies, as_json)
    if not replies:
        print(f"swarmd ctl: no drone of mission {mission!r} answered over Zenoh", file=sys.stderr)
        return EXIT_UNREACHABLE
    code = worst_exit_code(replies)
    if many and req["op"] == "start" and req.get("at") is not None and code == WORST:
        accepted = [r for r in replies if r.get("success")]
        for r in accepted:  # all or nothing: cancel the starts that were scheduled
            await query_control(opts, mission, {"op": "stop", "service": req["service"]},
                                str(r.get("drone")), wait_s)
        if accepted:
            print(f"swarmd ctl: a drone refused; cancelled the scheduled start of "
                  f"{', '.join(str(r.get('drone')) for r in accepted)}", file=sys.stderr)
    if expect is not None and len(replies) < expect:
        print(f"swarmd ctl: {len(replies)} of {expect} drones answered", file=sys.stderr)
        return EXIT_UNREACHABLE
    return code


def main(target: str, mission: str, drone: str, req: dict[str, Any], *,
         expect: int | None = None, timeout: float = 5.0, as_json: bool = False) -> int:
    """``swarmd ctl --zenoh``: the exit status (see the module docstring)."""
    try:
        opts = client_options(target)
        return asyncio.run(_run(opts, mission, drone, req, expect, timeout, as_json))
    except (SwarmdError, OSError) as exc:
        print(f"swarmd ctl: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
