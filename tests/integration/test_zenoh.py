"""zenoh:// between real Zenoh sessions in separate processes on loopback: peer to peer, through
a router process, with mutual TLS (certificates generated here with openssl), through the
shipped access-control router config, and a killed peer noticed by liveliness.

The child processes are small scripts run with this interpreter: an echo member (a
ZenohTransport that sends back every frame it gets, prefixed with ``echo:``) and a router (a
plain Zenoh session opened in router mode from a config file).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest

from swarmd.errors import TransportError
from swarmd.transports.base import TransportContext, open_transport

zenoh = pytest.importorskip("zenoh")

from swarmd.transports.zenoh import ZenohTransport  # noqa: E402

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[2]
ETC_ZENOH = ROOT / "etc" / "zenoh"
MISSION = "it"
WAIT_S = 10.0

ECHO = r"""
import asyncio, sys
from swarmd.transports.base import TransportContext, open_transport

async def main(url: str, drone: str) -> None:
    t = open_transport(url, TransportContext(drone, "it"))
    async with t:
        print("ready", flush=True)
        async for frame in t:
            t.send(b"echo:" + frame)

asyncio.run(main(sys.argv[1], sys.argv[2]))
"""

ROUTER = r"""
import json, sys, zenoh
config = zenoh.Config.from_file(sys.argv[1]) if sys.argv[1] != "-" else zenoh.Config()
config.insert_json5("mode", '"router"')
config.insert_json5("listen/endpoints", json.dumps([sys.argv[2]]))
config.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(config)
print("ready", flush=True)
sys.stdin.read()  # until the test closes our stdin (or kills us)
session.close()
"""


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@contextlib.asynccontextmanager
async def child(code: str, *args: str, cwd: Path | None = None
                ) -> AsyncIterator[asyncio.subprocess.Process]:
    """A child process running ``code``; yielded once it printed "ready"; killed on exit."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", code, *args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, cwd=cwd)
    try:
        assert proc.stdout is not None
        try:
            line = await asyncio.wait_for(proc.stdout.readline(), WAIT_S)
        except TimeoutError:
            line = b""
        if line.strip() != b"ready":
            proc.kill()
            _, err = await proc.communicate()
            raise AssertionError(f"child did not start: {line!r}\n{err.decode()[-2000:]}")
        yield proc
    finally:
        if proc.returncode is None:
            proc.kill()
        await proc.wait()


async def wait_for(cond: Callable[[], object], limit_s: float = WAIT_S) -> None:
    async with asyncio.timeout(limit_s):
        while not cond():  # noqa: ASYNC110 -- transport state has no event to wait on
            await asyncio.sleep(0.005)


async def ping(t: ZenohTransport, peer: str) -> bytes:
    """Wait for ``peer``'s token, send a frame and return the first frame that comes back."""
    await wait_for(lambda: peer in t.alive_peers)
    t.send(b"ping")
    async with asyncio.timeout(WAIT_S):
        return await anext(aiter(t))


def member(url: str, drone: str = "test") -> ZenohTransport:
    t = open_transport(url, TransportContext(drone, MISSION))
    assert isinstance(t, ZenohTransport)
    return t


async def test_peers_in_two_processes_exchange_frames() -> None:
    """A peer in another process, connected to ours over loopback TCP, echoes our frames."""
    port = free_tcp_port()
    async with member(f"zenoh://127.0.0.1:{port}") as t, \
            child(ECHO, f"zenoh://127.0.0.1:0?connect=tcp/127.0.0.1:{port}", "echo"):
        assert await ping(t, "echo") == b"echo:ping"
        assert t.stats.received == 1


async def test_clients_exchange_frames_through_a_router_process() -> None:
    """Two clients of a router (a Python session in router mode) reach each other through it."""
    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = f"zenoh://?mode=client&connect={router}"
    async with child(ROUTER, "-", router), child(ECHO, client, "echo"), member(client) as t:
        assert await ping(t, "echo") == b"echo:ping"
        assert t.describe()["listen"] is None  # no listener of our own: all via the router


async def test_a_killed_peer_is_noticed_by_liveliness_well_before_the_lease() -> None:
    """SIGKILLing a peer's process makes its liveliness token vanish within 2 s (lease: 10 s)."""
    port = free_tcp_port()
    events: list[tuple[str, bool, float]] = []
    t = member(f"zenoh://127.0.0.1:{port}")
    t.set_peer_listener(lambda peer, alive: events.append((peer, alive, time.monotonic())))
    async with t, child(ECHO, f"zenoh://127.0.0.1:0?connect=tcp/127.0.0.1:{port}",
                        "victim") as proc:
        await wait_for(lambda: ("victim", True) in [(p, a) for p, a, _ in events])
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        await wait_for(lambda: "victim" not in t.alive_peers, limit_s=2.0)
    gone = [at for p, alive, at in events if p == "victim" and not alive]
    assert gone and gone[0] - killed_at < 2.0


def make_certs(folder: Path) -> None:
    """A CA and certificates for the router and two drones (SAN 127.0.0.1), with openssl."""
    folder.mkdir()

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True,
                       timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=swarmd-test-ca")
    (folder / "san.ext").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth,clientAuth\n")
    for name in ("router", "drone1", "drone2"):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")


def client_tls_config(tmp: Path, endpoint: str, cert: str | None) -> Path:
    """etc/zenoh/client-tls.json5 with absolute paths, our router, and ``cert``'s key pair."""
    text = (ETC_ZENOH / "client-tls.json5").read_text()
    text = text.replace('"certs/', f'"{tmp}/certs/').replace("tls/127.0.0.1:7447", endpoint)
    if cert is None:  # no client certificate at all
        text = "\n".join(line for line in text.splitlines() if "connect_" not in line)
    else:
        text = text.replace("drone1", cert)
    path = tmp / f"client-{cert}.json5"
    path.write_text(text)
    return path


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
async def test_mutual_tls_through_the_shipped_router_config(tmp_path: Path) -> None:
    """With etc/zenoh/router-tls.json5, drones with CA-signed certificates exchange frames over
    TLS, and a client without a certificate cannot even open its session."""
    make_certs(tmp_path / "certs")
    router = f"tls/127.0.0.1:{free_tcp_port()}"
    c1 = client_tls_config(tmp_path, router, "drone1")
    c2 = client_tls_config(tmp_path, router, "drone2")
    bare = client_tls_config(tmp_path, router, None)
    async with child(ROUTER, str(ETC_ZENOH / "router-tls.json5"), router, cwd=tmp_path), \
            child(ECHO, f"zenoh://?mode=client&config={c2}", "echo"), \
            member(f"zenoh://?mode=client&config={c1}") as t:
        assert await ping(t, "echo") == b"echo:ping"
        with pytest.raises(TransportError, match="cannot open"):
            async with member(f"zenoh://?mode=client&config={bare}", "intruder"):
                pass


def test_access_control_router_carries_only_the_swarm_key_space() -> None:
    """Through etc/zenoh/router-acl.json5, puts, liveliness and queries on swarmd/** pass and
    the same on any other key expression are dropped."""
    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-c", ROUTER, str(ETC_ZENOH / "router-acl.json5"),
                             router], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    sessions = []
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"

        def client() -> object:
            config = zenoh.Config()
            for key, value in {"mode": "client", "connect/endpoints": [router],
                               "listen/endpoints": [],
                               "scouting/multicast/enabled": False}.items():
                config.insert_json5(key, json.dumps(value))
            session = zenoh.open(config)
            sessions.append(session)
            return session

        a, b = client(), client()
        got: list[str] = []
        for key in ("swarmd/it/gamma/*", "other/**"):
            b.declare_subscriber(key, lambda s: got.append(str(s.key_expr)))  # type: ignore[attr-defined]
            b.liveliness().declare_subscriber(  # type: ignore[attr-defined]
                key.replace("gamma", "alive"), lambda s: got.append("alive:" + str(s.key_expr)))
        for key in ("swarmd/it/ctl/b/status", "other/ctl/status"):
            b.declare_queryable(  # type: ignore[attr-defined]
                key, lambda q, k=key: (q.reply(k, b"ok"), q.drop()))
        deadline = time.monotonic() + WAIT_S
        while "swarmd/it/gamma/a" not in got:  # the router learns b's declarations first
            assert time.monotonic() < deadline, got
            a.put("other/thing", b"x")  # type: ignore[attr-defined]
            a.put("swarmd/it/gamma/a", b"x")  # type: ignore[attr-defined]
            time.sleep(0.05)
        a.liveliness().declare_token("other/alive/a")  # type: ignore[attr-defined]
        a.liveliness().declare_token("swarmd/it/alive/a")  # type: ignore[attr-defined]
        replies = [r.ok.payload.to_bytes() for r in a.get(  # type: ignore[attr-defined]
            "swarmd/it/ctl/*/status", timeout=2) if r.ok]
        refused = [r for r in a.get("other/ctl/status", timeout=0.5)]  # type: ignore[attr-defined]
        while "alive:swarmd/it/alive/a" not in got:
            assert time.monotonic() < deadline, got
            time.sleep(0.01)
        assert replies == [b"ok"]
        assert refused == []
        assert not [k for k in got if "other" in k]
    finally:
        for s in sessions:
            s.close()  # type: ignore[attr-defined]
        proc.kill()
        proc.communicate()  # reaps it and closes its pipes
