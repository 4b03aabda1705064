"""The one ROS 1 node of a swarmd process, shared by ``ros://`` and ``mavros://``.

rospy allows one ``init_node`` per process and never a second one against another master, so
the first user fixes the master, the node name and the address the node binds; later users with
the same master share the node, and one with another master gets a TransportError.

Signals: the node is started with ``disable_signals=True``. rospy then installs no handler and
the daemon's own SIGTERM/SIGINT handling (set the stop event, close everything, exit 0) stays in
charge; the transport and plugin unregister their topics and services when they close, and
rospy's own ``atexit`` hook unregisters the node when the process ends. rospy's threads are
daemon threads, so they never hold the process up.

The node binds only the address given (``ip``, by default 127.0.0.1): rospy binds loopback when
``ROS_IP`` is a 127.x address and every interface otherwise, so a swarm across machines sets
``ip=`` to the drone's own address on the swarm network.

:class:`LoopbackMaster` starts ``rosmaster --core`` on 127.0.0.1 for tests and benchmarks
(plain ``roscore`` also starts rosout, which binds every interface).
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import xmlrpc.client
from typing import Any
from urllib.parse import urlsplit

from swarmd.errors import ConfigError, TransportError

__all__ = [
    "LoopbackMaster",
    "ensure_node",
    "master_of",
    "master_problem",
    "node_name",
    "session_master",
]

_lock = threading.Lock()
_node: tuple[str, str] | None = None  # (master URI, resolved node name) once initialised


def node_name(text: str) -> str:
    """A valid ROS base name from ``text`` (letters, digits and _; starts with a letter)."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return name if name[:1].isalpha() else "n" + name


class _TimeoutTransport(xmlrpc.client.Transport):
    def __init__(self, timeout: float) -> None:
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host: Any) -> Any:
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn


def master_problem(master_uri: str, timeout: float = 2.0) -> str | None:
    """Why the ROS master at ``master_uri`` cannot be used, or None when it answers."""
    try:
        with xmlrpc.client.ServerProxy(master_uri, transport=_TimeoutTransport(timeout)) as proxy:
            reply: Any = proxy.getUri("/swarmd_probe")
        code, msg = reply[0], reply[1]
    except (OSError, xmlrpc.client.Error) as exc:
        return f"no ROS master answers at {master_uri}: {exc}"
    if code != 1:
        return f"the ROS master at {master_uri} refused getUri: {msg}"
    return None


def _quiet_deprecated_calls(owner: Any) -> None:
    """Point rospy 1.15's ``Condition.notifyAll()`` calls at ``notify_all``.

    Python 3.10+ warns on ``notifyAll``; under ``-W error`` (the test suite) that warning turns
    into an exception inside rospy's registration thread, which then retries forever.
    """
    for attr in ("cond", "_rostime_cond"):
        cond = getattr(owner, attr, None)
        if isinstance(cond, threading.Condition):
            cond.notifyAll = cond.notify_all  # type: ignore[method-assign]


class _ClosingTransport(xmlrpc.client.Transport):
    """Closes its connection after each call: rospy's uncached proxies are never closed."""

    def request(self, host: Any, handler: Any, request_body: Any, verbose: bool = False) -> Any:
        try:
            return super().request(host, handler, request_body, verbose)
        finally:
            self.close()


def _close_uncached_proxies() -> None:
    """Make rospy's one-off XML-RPC proxies (``xmlrpcapi(uri, cache=False)``) close their socket.

    rospy 1.15 drops them unclosed, so every connection to a publisher leaks a socket until the
    garbage collector finds it (a ResourceWarning, an error under the test suite's ``-W error``).
    """
    import sys

    import rospy.core

    original = rospy.core.xmlrpcapi
    if getattr(original, "_swarmd", False):
        return

    def xmlrpcapi(uri: str | None, cache: bool = True) -> Any:
        if cache or not uri or not uri.startswith("http://"):
            return original(uri, cache)
        return xmlrpc.client.ServerProxy(uri, transport=_ClosingTransport())

    xmlrpcapi._swarmd = True  # type: ignore[attr-defined]
    for name, module in list(sys.modules.items()):
        if name.startswith("rospy") and getattr(module, "xmlrpcapi", None) is original:
            module.xmlrpcapi = xmlrpcapi  # type: ignore[attr-defined]


def ensure_node(master_uri: str, ip: str, name: str) -> str:
    """Start this process's ROS node (once) and return its name; blocking, call off the loop.

    TransportError when the master does not answer, or when the node already runs against
    another master.
    """
    global _node
    with _lock:
        if _node is not None:
            if _node[0] != master_uri:
                raise TransportError(
                    f"ros: this process's ROS node already uses the master {_node[0]}; "
                    f"one process cannot also use {master_uri}"
                )
            return _node[1]
        problem = master_problem(master_uri)
        if problem is not None:
            raise TransportError(f"ros: {problem}")
        try:
            import rospy
            import rospy.impl.registration
        except ImportError as exc:
            raise TransportError(f"ros: rospy is not importable: {exc}") from exc
        os.environ["ROS_MASTER_URI"] = master_uri
        os.environ["ROS_IP"] = ip
        os.environ.pop("ROS_HOSTNAME", None)  # it would win over ROS_IP
        _quiet_deprecated_calls(rospy.rostime)
        _close_uncached_proxies()
        rospy.init_node(node_name(name), argv=[name], anonymous=False, disable_signals=True,
                        disable_rosout=True, disable_rostime=True)
        for listener in rospy.impl.registration.get_registration_listeners().listeners:
            _quiet_deprecated_calls(listener)
        _node = (master_uri, rospy.get_name())
        return _node[1]


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class LoopbackMaster:
    """``rosmaster --core`` on 127.0.0.1 (tests, benchmarks, examples); ``stop()`` ends it."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or free_tcp_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.home = tempfile.mkdtemp(prefix="swarmd-roshome-")
        self.env = {**os.environ, "ROS_IP": "127.0.0.1", "ROS_MASTER_URI": self.uri,
                    "ROS_HOME": self.home}
        self.env.pop("ROS_HOSTNAME", None)
        exe = shutil.which("rosmaster")
        if exe is None:
            raise TransportError("rosmaster is not installed (apt-get install python3-rosmaster)")
        # Debian's rosmaster runs on /usr/bin/python3: keep a venv's python out of its way
        for key in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV"):
            self.env.pop(key, None)
        self.proc = subprocess.Popen(
            [exe, "--core", "-p", str(self.port)], env=self.env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + 15.0
        while master_problem(self.uri, timeout=0.5) is not None:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise TransportError(f"rosmaster did not start on port {self.port}")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.home, ignore_errors=True)


_session: LoopbackMaster | None = None


def session_master() -> LoopbackMaster:
    """One loopback master for this whole process (stopped at exit); for tests and benches.

    It also points ``ROS_HOME`` at its temporary folder, so rospy's log files go there.
    """
    global _session
    with _lock:
        if _session is None:
            _session = LoopbackMaster()
            os.environ.setdefault("ROS_HOME", _session.home)
            atexit.register(_session.stop)
        return _session


def master_of(url: str, default_port: int = 11311) -> str:
    """The master URI of a ``ros://HOST:PORT/...`` or ``mavros://HOST:PORT`` URL."""
    parts = urlsplit(url)
    try:
        port = parts.port or default_port
    except ValueError as exc:
        raise ConfigError(f"{url}: bad ROS master port: {exc}") from None
    return f"http://{parts.hostname or '127.0.0.1'}:{port}"

