"""zenoh:// URLs, the Zenoh config they give (loopback-only defaults), the key space, and the
parsing of control queries; no network."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from swarmd.errors import ConfigError
from swarmd.transports.base import TransportContext

zenoh = pytest.importorskip("zenoh")

from swarmd.transports.zenoh import ZenohTransport  # noqa: E402
from swarmd.transports.zenoh_config import (  # noqa: E402
    control_key,
    gamma_key,
    loopback_urls,
    parse_url,
    session_config,
)
from swarmd.transports.zenoh_ctl import client_options, worst_exit_code  # noqa: E402

pytestmark = pytest.mark.timeout(30)
ETC_ZENOH = Path(__file__).resolve().parents[2] / "etc" / "zenoh"


def config_of(url: str) -> Any:
    return session_config(parse_url(url), zenoh)


def get(config: Any, key: str) -> Any:
    return json.loads(config.get_json(key))


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("zenoh://?lisen=tcp/127.0.0.1:1", "unknown query key 'lisen'"),
        ("zenoh://?listen=127.0.0.1:7447", "listen"),
        ("zenoh://?connect=carrier/x", "connect"),
        ("zenoh://?mode=router", "mode"),
        ("zenoh://?mode=client", "mode=client needs connect"),
        ("zenoh://?multicast=maybe", "multicast"),
        ("zenoh://?prefix=a/b", "prefix"),
        ("zenoh://?mode=peer&mode=client", "2 times"),
        ("zenoh://127.0.0.1:99999", "port"),
        ("zenoh://127.0.0.1:7447/path", "path"),
    ],
)
def test_bad_zenoh_url_is_a_config_error(url: str, needle: str) -> None:
    """A bad zenoh:// URL raises ConfigError whose message names the culprit."""
    with pytest.raises(ConfigError, match=needle):
        parse_url(url)


def test_default_is_a_loopback_peer_without_multicast() -> None:
    """zenoh:// alone is a peer listening on 127.0.0.1 only, with multicast scouting off."""
    config = config_of("zenoh://")
    assert get(config, "mode") == "peer"
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(config, "scouting/multicast/enabled") is False


def test_host_port_is_a_loopback_tcp_listener_and_connects_are_kept() -> None:
    """zenoh://HOST:PORT listens on tcp/HOST:PORT; connect= endpoints are passed on in order."""
    config = config_of("zenoh://:7447?connect=tcp/127.0.0.1:7448&connect=tls/127.0.0.1:7449")
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7448", "tls/127.0.0.1:7449"]


def test_client_listens_nowhere() -> None:
    """A client opens no listener unless asked (all its traffic goes through the router)."""
    config = config_of("zenoh://?mode=client&connect=tcp/127.0.0.1:7447")
    assert get(config, "mode") == "client"
    assert get(config, "listen/endpoints") == []


def test_config_file_keeps_safe_defaults_for_what_it_leaves_out(tmp_path: Path) -> None:
    """A config file that sets only connect still gets loopback listening and no multicast."""
    path = tmp_path / "z.json5"
    path.write_text('{ connect: { endpoints: ["tcp/127.0.0.1:7000"] } }')
    config = config_of(f"zenoh://?config={path}")
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(config, "scouting/multicast/enabled") is False


def test_config_file_wins_over_defaults_and_the_url_wins_over_the_file(tmp_path: Path) -> None:
    """The file's own listen and mode are kept; an explicit URL key overrides the file."""
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:7001"] },'
                    ' connect: { endpoints: ["tcp/127.0.0.1:7000"] } }')
    config = config_of(f"zenoh://?config={path}")
    assert get(config, "mode") == "client"
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    config = config_of(f"zenoh://127.0.0.1:7002?mode=peer&config={path}")
    assert get(config, "mode") == "peer"
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7002"]


def test_missing_config_file_names_it(tmp_path: Path) -> None:
    """A config= file that does not exist is an error naming the file."""
    with pytest.raises(ConfigError, match=r"nope\.json5"):
        config_of(f"zenoh://?config={tmp_path / 'nope.json5'}")


@pytest.mark.parametrize("name", sorted(p.name for p in ETC_ZENOH.glob("*.json5")))
def test_every_shipped_zenoh_config_loads(name: str) -> None:
    """Every JSON5 file in etc/zenoh/ is a Zenoh config that Zenoh itself accepts."""
    config = zenoh.Config.from_file(str(ETC_ZENOH / name))
    listen = json.dumps(get(config, "listen/endpoints"))
    assert "[::]" not in listen and "0.0.0.0" not in listen  # never every interface


def test_key_space() -> None:
    """Gamma, liveliness and control keys follow swarmd/<mission>/<kind>/<drone>/..."""
    assert gamma_key("swarmd", "m", "d1") == "swarmd/m/gamma/d1"
    assert gamma_key("swarmd", "m") == "swarmd/m/gamma/*"
    assert control_key("swarmd", "m", "*", "start", "consensus") == "swarmd/m/ctl/*/start/consensus"
    t = ZenohTransport.from_url("zenoh://?prefix=fleet", TransportContext("d1", "m"))
    assert (t.key, t.subscription, t.token_key) == (
        "fleet/m/gamma/d1", "fleet/m/gamma/*", "fleet/m/alive/d1")


@pytest.mark.parametrize("drone", ["a/b", "*", "", "x y", "d$1"])
def test_ids_that_cannot_be_key_chunks_are_refused(drone: str) -> None:
    """A drone id that is not a single key chunk is a ConfigError, before any I/O."""
    with pytest.raises(ConfigError, match="drone id"):
        ZenohTransport.from_url("zenoh://", TransportContext(drone, "m"))


def test_loopback_urls_chain_the_peers() -> None:
    """The demo's URLs: distinct loopback ports, each peer connecting to the ones before it."""
    urls = loopback_urls(3)
    opts = [parse_url(u) for u in urls]
    ports = [o.listen[0] for o in opts if o.listen]
    assert len(set(ports)) == 3 and all(p.startswith("tcp/127.0.0.1:") for p in ports)
    assert [o.connect or () for o in opts] == [(), (ports[0],), (ports[0], ports[1])]


@pytest.mark.parametrize(
    ("key", "body", "expected"),
    [
        ("swarmd/m/ctl/*/start/consensus", b'{"at": 12.5}',
         {"op": "start", "service": "consensus", "at": 12.5}),
        ("swarmd/m/ctl/d1/stop/trajectory", b"", {"op": "stop", "service": "trajectory"}),
        ("swarmd/m/ctl/d1/status", b"", {"op": "status"}),
        ("swarmd/m/ctl/d1/disturb/stop", b'{"duration": 3}',
         {"op": "disturb", "kind": "stop", "duration": 3}),
    ],
)
def test_control_keys_map_to_the_socket_requests(key: str, body: bytes,
                                                 expected: dict[str, Any]) -> None:
    """A control query's key and JSON payload give the Unix socket's request."""
    t = ZenohTransport.from_url("zenoh://", TransportContext("d1", "m"))
    req, _ = t._control_request(key, body)
    assert req == expected


@pytest.mark.parametrize(
    ("key", "body", "needle"),
    [
        ("swarmd/m/ctl/d1/**", b"", "OP"),
        ("swarmd/m/ctl/d1/start", b"", "one service"),
        ("swarmd/m/ctl/d1/start/coffee", b"", "service"),
        ("swarmd/m/ctl/d1/status", b"[1]", "JSON object"),
        ("swarmd/m/ctl/d1/status", b"{", "not JSON"),
        ("swarmd/m/ctl/d1/start/consensus", b'{"at": "soon"}', "unix time"),
        ("swarmd/m/ctl/d1/status", b" " * 5000, "too long"),
    ],
)
def test_bad_control_queries_are_refused(key: str, body: bytes, needle: str) -> None:
    """A malformed control query is refused with a reason (it never reaches the daemon)."""
    from swarmd.control import ControlError

    t = ZenohTransport.from_url("zenoh://", TransportContext("d1", "m"))
    with pytest.raises(ControlError, match=needle):
        t._control_request(key, body)


def test_worst_exit_code_and_client_options() -> None:
    """ctl --zenoh exits with the worst code replied; bare endpoints make a listen-less client."""
    assert worst_exit_code([{"exit_code": 0}, {"exit_code": 2}]) == 2
    assert worst_exit_code([{"exit_code": 0}, {"exit_code": "x"}]) == 3
    opts = client_options("tcp/127.0.0.1:7447,tcp/127.0.0.1:7448")
    assert (opts.mode, opts.listen) == ("client", ())
    assert opts.connect == ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448")
