"""``zenoh://`` URLs: parsing, the key space, and the Zenoh session config they give.

This module does not import Zenoh, so URLs can be checked (and the key space computed) where
Zenoh is not installed; :func:`session_config` takes the ``zenoh`` module as an argument.

URL::

    zenoh://[HOST:PORT][?mode=peer|client&listen=EP&connect=EP&multicast=0|1&gossip=0|1
                        &config=FILE&prefix=swarmd&control=1|0]

``HOST:PORT``   shorthand for ``listen=tcp/HOST:PORT``
``mode``        ``peer`` (default): talk to the other drones directly; ``client``: go through a
                router (give it with ``connect``)
``listen``      a Zenoh endpoint to listen on, ``PROTO/ADDRESS`` (``tcp/127.0.0.1:7447``,
                ``tls/127.0.0.1:7447``...); repeatable
``connect``     a Zenoh endpoint to connect to (another drone, a router); repeatable
``multicast``   UDP multicast scouting (default 0: off)
``gossip``      gossip scouting over the sessions already open (default 1: on), which is how
                peers find each other's listen endpoints without multicast
``config``      a Zenoh JSON5 config file passed through to Zenoh (TLS, access control, ...);
                relative paths are relative to the working directory
``prefix``      the first chunk of every key (default ``swarmd``)
``control``     answer the control services as Zenoh queryables (default 1)

Defaults: swarmd never uses Zenoh's own defaults of listening on every interface and scouting
by UDP multicast. Without ``listen`` a peer listens on ``tcp/127.0.0.1:0`` (loopback, a port of
the system's choice) and a client listens nowhere; multicast scouting is off unless asked for.
With ``config=FILE`` the file is the base: the URL's explicit keys override it, and swarmd's
defaults fill in only what the file leaves at Zenoh's defaults (mode, listen endpoints,
multicast scouting, and a deeper send queue: ``TX_QUEUE_BATCHES``).

Key space (``<prefix>`` is ``swarmd`` by default, ``<mission>`` the mission id on the wire)::

    <prefix>/<mission>/gamma/<drone>           gamma frames (one publisher per drone; every
                                               drone subscribes to <prefix>/<mission>/gamma/*)
    <prefix>/<mission>/alive/<drone>           each daemon's liveliness token
    <prefix>/<mission>/ctl/<drone>/<op>[/<arg>]  control queryables: start/consensus,
                                               stop/trajectory, status, disturb/stop ...
                                               (a query on ctl/*/... reaches every drone)
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any
from urllib.parse import SplitResult

from swarmd.errors import ConfigError

from .base import parse_host_port, single, split_url

__all__ = [
    "DEFAULT_PREFIX",
    "ZenohOptions",
    "alive_key",
    "check_chunk",
    "control_key",
    "gamma_key",
    "loopback_urls",
    "parse_url",
    "session_config",
]

DEFAULT_PREFIX = "swarmd"
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
# Frames are sent express (one batch each) with congestion control DROP, so send() never
# blocks; Zenoh's default of 2 queued batches per priority then drops a burst whenever its
# sending thread is starved for a millisecond (seen on two loaded cores). 16 is 1 MiB a link.
TX_QUEUE_KEY = "transport/link/tx/queue/size/data"
TX_QUEUE_BATCHES = 16
QUERY_KEYS = frozenset(
    {"mode", "listen", "connect", "multicast", "gossip", "config", "prefix", "control"}
)
MODES = ("peer", "client")
PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "serial"})
_BAD_CHUNK = re.compile(r"[/*$?#\s]")
_TRUE = {"1", "true", "on", "yes"}
_FALSE = {"0", "false", "off", "no"}


@dataclass(frozen=True)
class ZenohOptions:
    """What a ``zenoh://`` URL asks for (see the module docstring)."""

    mode: str | None = None  # None: the config file's, else "peer"
    listen: tuple[str, ...] | None = None  # None: the config file's, else swarmd's default
    connect: tuple[str, ...] | None = None
    multicast: bool | None = None  # None: the config file's, else off
    gossip: bool | None = None
    config: str | None = None
    prefix: str = DEFAULT_PREFIX
    control: bool = True


def check_chunk(value: str, what: str) -> str:
    """``value`` if it can be one chunk of a key expression; ConfigError naming ``what``."""
    if not value or _BAD_CHUNK.search(value):
        raise ConfigError(
            f"zenoh transport: {what} {value!r} cannot be a key chunk "
            "(it must be non-empty, without '/', '*', '$', '?', '#' or spaces)"
        )
    return value


def gamma_key(prefix: str, mission: str, drone: str = "*") -> str:
    return f"{prefix}/{mission}/gamma/{drone}"


def alive_key(prefix: str, mission: str, drone: str = "*") -> str:
    return f"{prefix}/{mission}/alive/{drone}"


def control_key(prefix: str, mission: str, drone: str = "*", *rest: str) -> str:
    return "/".join((prefix, mission, "ctl", drone, *rest))


def _endpoint(text: str, key: str, url: str) -> str:
    proto, sep, address = text.partition("/")
    if not sep or not address or proto not in PROTOCOLS:
        known = ", ".join(sorted(PROTOCOLS))
        raise ConfigError(
            f"transport URL {url!r}: {key}={text!r} must be PROTO/ADDRESS with PROTO one of "
            f"{known} (e.g. tcp/127.0.0.1:7447)"
        )
    return text


def _flag(query: dict[str, list[str]], key: str, url: str) -> bool | None:
    text = single(query, key, url)
    if text is None:
        return None
    lowered = text.lower()
    if lowered in _TRUE:
        return True
    if lowered in _FALSE:
        return False
    raise ConfigError(f"transport URL {url!r}: {key}={text!r} must be 0 or 1")


def parse_url(url: str) -> ZenohOptions:
    """The options of a ``zenoh://`` URL; ConfigError naming the key that is wrong. No I/O."""
    parts: SplitResult
    parts, query = split_url(url, "zenoh", QUERY_KEYS)
    if parts.path not in ("", "/"):
        raise ConfigError(f"transport URL {url!r}: a path is not allowed (use query keys)")
    listen: list[str] | None = None
    if parts.netloc:
        host, port = parse_host_port(parts.netloc, "listen address", url, "127.0.0.1")
        bracketed = f"[{host}]" if ":" in host else host
        listen = [f"tcp/{bracketed}:{port}"]
    if "listen" in query:
        listen = (listen or []) + [_endpoint(v, "listen", url) for v in query["listen"]]
    connect = [_endpoint(v, "connect", url) for v in query.get("connect", [])]
    mode = single(query, "mode", url)
    if mode is not None and mode not in MODES:
        raise ConfigError(f"transport URL {url!r}: mode={mode!r} must be peer or client")
    config = single(query, "config", url)
    if config is not None and not config:
        raise ConfigError(f"transport URL {url!r}: config= needs a file name")
    prefix = single(query, "prefix", url) or DEFAULT_PREFIX
    try:
        check_chunk(prefix, "prefix")
    except ConfigError as exc:
        raise ConfigError(f"transport URL {url!r}: {exc}") from None
    multicast = _flag(query, "multicast", url)
    if mode == "client" and not connect and config is None and not multicast:
        raise ConfigError(
            f"transport URL {url!r}: mode=client needs connect=ENDPOINT (a router), "
            "or multicast=1, or a config file"
        )
    control = _flag(query, "control", url)
    return ZenohOptions(
        mode=mode,
        listen=tuple(listen) if listen is not None else None,
        connect=tuple(connect) if connect else None,
        multicast=multicast,
        gossip=_flag(query, "gossip", url),
        config=config,
        prefix=prefix,
        control=True if control is None else control,
    )


def _get(config: Any, key: str) -> Any:
    text = config.get_json(key)
    return json.loads(text) if isinstance(text, str) else text


def session_config(opts: ZenohOptions, zenoh: ModuleType) -> Any:
    """The ``zenoh.Config`` for ``opts``: the file (if any), then the URL, then safe defaults."""
    defaults = zenoh.Config()
    if opts.config is not None:
        path = Path(opts.config)
        if not path.is_file():
            raise ConfigError(f"zenoh transport: config file {opts.config!r} not found")
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh.ZError; the message names the bad field
            raise ConfigError(f"zenoh transport: config file {opts.config!r}: {exc}") from None
    else:
        config = zenoh.Config()

    def untouched(key: str) -> bool:
        return bool(_get(config, key) == _get(defaults, key))

    def put(key: str, value: object) -> None:
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as exc:  # zenoh.ZError
            raise ConfigError(f"zenoh transport: cannot set {key} = {value!r}: {exc}") from None

    if opts.mode is not None:
        put("mode", opts.mode)
    elif untouched("mode"):
        put("mode", "peer")
    mode = _get(config, "mode") or "peer"
    if opts.listen is not None:
        put("listen/endpoints", list(opts.listen))
    elif untouched("listen/endpoints"):
        put("listen/endpoints", [LOOPBACK_LISTEN] if mode == "peer" else [])
    if opts.connect is not None:
        put("connect/endpoints", list(opts.connect))
    if opts.multicast is not None:
        put("scouting/multicast/enabled", opts.multicast)
    elif untouched("scouting/multicast/enabled"):
        put("scouting/multicast/enabled", False)
    if opts.multicast and untouched("scouting/multicast/interface"):
        put("scouting/multicast/interface", "lo")  # loopback unless the config file says
    if opts.gossip is not None:
        put("scouting/gossip/enabled", opts.gossip)
    if untouched(TX_QUEUE_KEY):  # room for a burst of express frames on a starved CPU
        put(TX_QUEUE_KEY, TX_QUEUE_BATCHES)
    return config


def loopback_urls(n: int, extra: str = "") -> list[str]:
    """``zenoh://`` URLs of ``n`` peers on loopback (as ``swarmd demo --transport zenoh`` writes):
    each listens on a free 127.0.0.1 TCP port and connects to the peers before it; gossip tells
    the later peers about each other. ``extra`` is appended to each query (``&config=...``)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.bind(("127.0.0.1", 0))
        ports = [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()
    return [
        f"zenoh://127.0.0.1:{port}?gossip=1"
        + "".join(f"&connect=tcp/127.0.0.1:{p}" for p in ports[:i])
        + extra
        for i, port in enumerate(ports)
    ]
