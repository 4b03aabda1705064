"""The Dockerfile and etc/compose.yaml, read without a container engine (none runs here).

``compose.yaml`` is written in a plain subset of YAML: block mappings and block lists,
scalars (plain, or double-quoted JSON strings), JSON-style flow lists, ``#`` comments, no
anchors. :func:`load_compose` reads that subset and refuses anything else, so the file stays
readable here without PyYAML. tests/integration/test_netns.py loads this module to run the
compose file's commands in network namespaces.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import shlex
from pathlib import Path
from typing import Any

import pytest

from swarmd.cli import build_parser
from swarmd.config import load_config

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "etc" / "compose.yaml"
DOCKERIGNORE = ROOT / ".dockerignore"
SWARMD_IMAGE = "swarmd:local"


# ------------------------------------------------------------------ the YAML subset
def _scalar(text: str, where: str) -> Any:
    text = text.strip()
    if text.startswith(("[", "{", '"')):
        try:
            return json.loads(text)
        except ValueError as exc:
            raise ValueError(f"{where}: not JSON: {text!r} ({exc})") from None
    if text.startswith(("'", "&", "*", "!", "|", ">")):
        raise ValueError(f"{where}: outside the YAML subset: {text!r}")
    return text


def _strip_comment(line: str) -> str:
    out, quoted = [], False
    for i, ch in enumerate(line):
        if ch == '"' and (i == 0 or line[i - 1] != "\\"):
            quoted = not quoted
        if ch == "#" and not quoted and (i == 0 or line[i - 1] in " \t"):
            break
        out.append(ch)
    return "".join(out).rstrip()


def load_compose(text: str) -> dict[str, Any]:
    """Parse the YAML subset compose.yaml is written in (see the module docstring)."""
    lines = []
    for n, raw in enumerate(text.splitlines(), 1):
        if "\t" in raw:
            raise ValueError(f"line {n}: a tab")
        line = _strip_comment(raw)
        if line.strip():
            lines.append((n, len(line) - len(line.lstrip(" ")), line.strip()))
    pos = 0

    def block(indent: int) -> Any:
        nonlocal pos
        n, ind, first = lines[pos]
        if ind != indent:
            raise ValueError(f"line {n}: indentation {ind}, expected {indent}")
        if first.startswith("- "):
            items: list[Any] = []
            while pos < len(lines) and lines[pos][1] == indent and lines[pos][2].startswith("- "):
                n, _, s = lines[pos]
                body = s[2:]
                if re.match(r"^[A-Za-z_][\w.-]*:( |$)", body):  # a map item: "- key: value"
                    lines[pos] = (n, indent + 2, body)
                    items.append(block(indent + 2))
                else:
                    items.append(_scalar(body, f"line {n}"))
                    pos += 1
            return items
        mapping: dict[str, Any] = {}
        while pos < len(lines) and lines[pos][1] == indent and not lines[pos][2].startswith("- "):
            n, _, s = lines[pos]
            m = re.match(r"^([A-Za-z_][\w.-]*):(?: (.*))?$", s)
            if not m:
                raise ValueError(f"line {n}: expected 'key: value', got {s!r}")
            key, value = m.group(1), m.group(2)
            if key in mapping:
                raise ValueError(f"line {n}: duplicate key {key!r}")
            pos += 1
            if value is not None and value.strip():
                mapping[key] = _scalar(value, f"line {n}")
            elif pos < len(lines) and lines[pos][1] > indent:
                mapping[key] = block(lines[pos][1])
            elif pos < len(lines) and lines[pos][1] == indent and lines[pos][2].startswith("- "):
                mapping[key] = block(indent)  # a list at the key's own indentation
            else:
                mapping[key] = None
        if pos < len(lines) and lines[pos][1] > indent:
            n = lines[pos][0]
            raise ValueError(f"line {n}: unexpected indentation")
        return mapping

    doc = block(0)
    if pos != len(lines):
        raise ValueError(f"line {lines[pos][0]}: unexpected content")
    if not isinstance(doc, dict):
        raise ValueError("the document is not a mapping")
    return doc


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR}`` and ``${VAR:-default}`` substitution."""
    def sub(m: re.Match[str]) -> str:
        name, default = m.group(1), m.group(3)
        got = env.get(name, "")
        return got if got else (default or "")

    return re.sub(r"\$\{([A-Za-z_]\w*)(:-([^}]*))?\}", sub, value)


# ------------------------------------------------------------------ the Dockerfile
def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    cur = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not cur and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        cur += line
        word, _, rest = cur.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        cur = ""
    return out


def stages(text: str) -> list[list[tuple[str, str]]]:
    """The instructions of each build stage, FROM first."""
    out: list[list[tuple[str, str]]] = []
    for ins in dockerfile_instructions(text):
        if ins[0] == "FROM":
            out.append([])
        out[-1].append(ins)
    return out


def exec_form(args: str) -> list[str]:
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), args
    return value


def image_env() -> dict[str, str]:
    """The ENV of the final stage (``ENV K=V K=V`` form)."""
    env: dict[str, str] = {}
    for word, args in stages(DOCKERFILE.read_text())[-1]:
        if word == "ENV":
            for item in shlex.split(args):
                k, _, v = item.partition("=")
                env[k] = v
    return env


def image_entrypoint() -> list[str]:
    return next(exec_form(a) for w, a in stages(DOCKERFILE.read_text())[-1] if w == "ENTRYPOINT")


def swarmd_services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in compose["services"].items()
            if svc.get("image") == SWARMD_IMAGE}


def profile(svc: dict[str, Any]) -> str | None:
    """The service's profile (each has at most one here); None: started by a plain ``up``."""
    profiles = svc.get("profiles") or [None]
    assert len(profiles) == 1, profiles
    return profiles[0]


def profile_services(compose: dict[str, Any], prof: str | None) -> dict[str, dict[str, Any]]:
    """Every service of one set: the plain drones (None), or those of profile ``prof``."""
    return {n: s for n, s in compose["services"].items() if profile(s) == prof}


def drone_services(compose: dict[str, Any], prof: str | None) -> dict[str, dict[str, Any]]:
    """The ``swarmd run`` services of one set."""
    return {n: s for n, s in swarmd_services(compose).items()
            if profile(s) == prof and s["command"][0] == "run"}


def drone_id(name: str, svc: dict[str, Any]) -> str:
    """The drone a service flies: its name without the ``-<profile>`` suffix."""
    prof = profile(svc)
    return name.removesuffix(f"-{prof}") if prof else name


def address(svc: dict[str, Any]) -> str:
    addr: str = svc["networks"]["swarm"]["ipv4_address"]
    return addr


def service_config(svc: dict[str, Any]) -> Path:
    argv = svc["command"]
    return host_path(argv[argv.index("--config") + 1], svc)


def working_dir(svc: dict[str, Any]) -> Path | None:
    """The host folder behind the service's ``working_dir`` (None: the image's WORKDIR)."""
    wd = svc.get("working_dir")
    return None if wd is None else host_path(wd, svc)


def load_service_config(svc: dict[str, Any], env: dict[str, str] | None = None) -> Any:
    """The service's config, loaded from its working directory (relative paths in URLs)."""
    cwd = working_dir(svc)
    old = Path.cwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        return load_config(service_config(svc), env={} if env is None else env)
    finally:
        os.chdir(old)


def host_path(container_path: str, svc: dict[str, Any]) -> Path:
    """The host file behind a path inside a service's container, through its bind mounts."""
    best: tuple[str, str] | None = None
    for vol in svc.get("volumes", []):
        src, dst = vol.split(":")[:2]
        if (container_path == dst or container_path.startswith(dst.rstrip("/") + "/")) and (
                best is None or len(dst) > len(best[1])):
            best = (src, dst)
    assert best is not None, f"{container_path} is not under any volume of the service"
    rel = container_path[len(best[1]):].lstrip("/")
    return (COMPOSE.parent / best[0] / rel).resolve()


def assert_swarmd_command(argv: list[str], where: str) -> None:
    """``argv`` (without the leading ``swarmd``) parses with the swarmd CLI."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        raise AssertionError(f"{where}: `swarmd {shlex.join(argv)}` is not a swarmd command "
                             f"(argparse exit {exc.code})") from None
    assert getattr(args, "func", None) is not None, f"{where}: {argv} names no command"


# ------------------------------------------------------------------ tests
def test_yaml_subset_reader() -> None:
    """The reader parses maps, lists, list items that are maps, JSON flow lists and comments,
    and refuses what it does not speak (anchors, tabs, bad indentation)."""
    doc = load_compose('a: 1\nb:\n  - x\n  - "y # not a comment"\nc:\n  d: ["p", "q"]  # c\n'
                       "  e:\n    - f: g\n      h: i\n")
    assert doc == {"a": "1", "b": ["x", "y # not a comment"],
                   "c": {"d": ["p", "q"], "e": [{"f": "g", "h": "i"}]}}
    for bad in ("a: &x 1\n", "a:\n\t- b\n", "a:\n  b: 1\n    c: 2\n", "a: 1\na: 2\n"):
        with pytest.raises(ValueError):
            load_compose(bad)


def test_dockerfile_two_stages_slim_non_root() -> None:
    """The Dockerfile has a build stage and a slim runtime stage that copies only the venv from
    it, installs no compiler, runs as a non-root user, keeps records in a volume and checks
    health with `swarmd ctl ... status`."""
    build, final = stages(DOCKERFILE.read_text())
    assert build[0][1].endswith(" AS build") and "slim" in build[0][1]
    assert "slim" in final[0][1] and " AS " not in final[0][1]
    runs = " ".join(a for w, a in final if w == "RUN")
    for compiler in ("build-essential", "gcc", "g++", "clang", "make "):
        assert compiler not in runs, compiler
    assert "apt-get install" not in runs
    copies = [a for w, a in final if w == "COPY"]
    assert any(c.startswith("--from=build /opt/swarmd ") for c in copies), copies
    user = next(a for w, a in reversed(final) if w == "USER")
    assert user.split(":")[0] not in ("0", "root"), user
    assert exec_form(next(a for w, a in final if w == "VOLUME")) == ["/records"]
    assert image_env()["SWARMD_RECORDING_PATH"].startswith("/records/")
    assert image_entrypoint() == ["swarmd"]
    health = next(a for w, a in final if w == "HEALTHCHECK")
    argv = exec_form(health.split(" CMD ", 1)[1])
    assert argv[0] == "swarmd" and argv[-1] == "status"
    assert_swarmd_command(argv[1:], "HEALTHCHECK")
    assert argv[argv.index("--socket") + 1] == image_env()["SWARMD_CONTROL_SOCKET"]
    cmd = exec_form(next(a for w, a in final if w == "CMD"))
    assert_swarmd_command(cmd, "CMD")


def test_dockerfile_copies_only_what_exists_and_is_not_ignored() -> None:
    """Every COPY source from the build context exists, and .dockerignore keeps out local state
    (.git, .venv, runs) but none of what the Dockerfile copies."""
    ignored = [ln.strip() for ln in DOCKERIGNORE.read_text().splitlines()
               if ln.strip() and not ln.startswith("#")]
    for must in (".git", ".venv", "runs"):
        assert must in ignored, must
    for word, args in dockerfile_instructions(DOCKERFILE.read_text()):
        if word != "COPY" or args.startswith("--from="):
            continue
        *sources, _dest = args.split()
        for src in sources:
            assert (ROOT / src).exists(), src
            assert src.rstrip("/") not in ignored, f"{src} is copied but .dockerignore drops it"


def test_compose_commands_are_swarmd_commands() -> None:
    """Every swarmd service of compose.yaml runs a command the swarmd CLI accepts: the drones
    on a config that exists through its bind mounts, loads and flies the drone the service is
    named after, the autopilots a px4 `sim-autopilot` inside a MAVLink drone's network."""
    compose = load_compose(COMPOSE.read_text())
    services = swarmd_services(compose)
    assert image_entrypoint() == ["swarmd"]
    for prof in (None, "zenoh", "mavlink"):
        assert {drone_id(n, s) for n, s in drone_services(compose, prof).items()} == \
            {"drone1", "drone2", "drone3"}, prof
    env = {"SWARMD_START_AT": "1700000000"}
    autopilots = 0
    for name, svc in services.items():
        argv = svc["command"]
        assert_swarmd_command(argv, f"service {name}")
        if argv[0] == "sim-autopilot":
            autopilots += 1
            assert profile(svc) == "mavlink" and argv[argv.index("--flavour") + 1] == "px4"
            assert argv[argv.index("--listen") + 1].startswith("udp://127.0.0.1:"), name
            owner = svc["network_mode"].removeprefix("service:")
            assert drone_services(compose, "mavlink").get(owner), (name, owner)
            continue
        assert argv[0] == "run", name
        cfg = service_config(svc)
        assert cfg.is_file(), cfg
        environment = {k: interpolate(v, env) for k, v in svc.get("environment", {}).items()}
        loaded = load_service_config(svc, env={**image_env(), **environment})
        assert loaded.drone.id == drone_id(name, svc)
        assert loaded.control.autostart_at == 1700000000.0
        assert loaded.safety.exit_when_done and loaded.control.autostart == "consensus"
        assert host_path(loaded.recording.path.split("{")[0] + "x", svc).parent == \
            (ROOT / "runs" / "compose").resolve()
    assert autopilots == 3


def _query(url: str, key: str) -> list[str]:
    return re.findall(rf"[?&]{key}=([^&]+)", url)


def test_compose_addresses_are_consistent() -> None:
    """Every service has its own address inside the subnet; the udp:// drones bind theirs and
    send to every drone of their set, the zenoh:// drones connect to their set's router where
    its config listens, and each MAVLink drone talks to the autopilot in its network."""
    compose = load_compose(COMPOSE.read_text())
    net = compose["networks"]["swarm"]["ipam"]["config"][0]["subnet"]
    subnet = ipaddress.ip_network(net)
    addrs = {name: address(svc) for name, svc in compose["services"].items()
             if "network_mode" not in svc}
    assert len(set(addrs.values())) == len(addrs)
    assert all(ipaddress.ip_address(a) in subnet for a in addrs.values())
    for prof in (None, "mavlink"):
        drones = drone_services(compose, prof)
        for name, svc in drones.items():
            cfg = load_service_config(svc)
            url = cfg.transport.url
            bind = url.split("://", 1)[1].split("?", 1)[0]
            assert url.startswith("udp://") and bind == f"{addrs[name]}:47000", (name, url)
            peers = set(re.findall(r"peer=([\d.]+):47000", url))
            assert {addrs[n] for n in drones} - {addrs[name]} <= peers, (name, peers)
            if prof == "mavlink":
                (ap,) = [a for a in compose["services"].values()
                         if a.get("network_mode") == f"service:{name}"]
                listen = ap["command"][ap["command"].index("--listen") + 1]
                vehicle = cfg.vehicle.url
                assert vehicle.startswith("mavlink+udp://127.0.0.1:"), vehicle
                assert _query(vehicle, "peer") == [listen.removeprefix("udp://")], (name, vehicle)
    router = compose["services"]["router"]
    assert profile(router) == "zenoh"
    rcfg = router_config(router)
    assert rcfg["mode"] == "router"
    (endpoint,) = rcfg["listen"]["endpoints"]
    port = endpoint.rpartition(":")[2]
    for name, svc in drone_services(compose, "zenoh").items():
        url = load_service_config(svc).transport.url
        assert url.startswith("zenoh://?") and _query(url, "mode") == ["client"], url
        assert _query(url, "connect") == [f"tcp/{addrs['router']}:{port}"], (name, url)
        assert "router" in svc["depends_on"]


def router_config(router: dict[str, Any]) -> dict[str, Any]:
    """The router service's ``-c`` config file, read as JSON5 by Zenoh itself."""
    zenoh = pytest.importorskip("zenoh")
    argv = router["command"]
    path = host_path(argv[argv.index("-c") + 1], router)
    conf = zenoh.Config.from_file(str(path))
    return {k: json.loads(conf.get_json(k)) for k in ("mode", "listen", "scouting", "transport")}


def test_compose_zenoh_sessions_share_a_short_lease() -> None:
    """The router's config and the drones' Zenoh config load in Zenoh, the router scouts by no
    multicast, and both announce the same short lease (a cut drone dropped within a second)."""
    zenoh = pytest.importorskip("zenoh")
    from swarmd.transports.zenoh_config import parse_url, session_config

    compose = load_compose(COMPOSE.read_text())
    rcfg = router_config(compose["services"]["router"])
    assert rcfg["scouting"]["multicast"]["enabled"] is False
    lease = rcfg["transport"]["link"]["tx"]["lease"]
    assert lease <= 1000
    for name, svc in drone_services(compose, "zenoh").items():
        url = load_service_config(svc).transport.url
        opts = parse_url(url)
        assert opts.config is not None
        cwd = working_dir(svc)
        assert cwd is not None and (cwd / opts.config).is_file(), (name, opts.config)
        old = Path.cwd()
        try:
            os.chdir(cwd)
            conf = session_config(opts, zenoh)
        finally:
            os.chdir(old)
        assert json.loads(conf.get_json("transport/link/tx/lease")) == lease, name
        assert json.loads(conf.get_json("mode")) == "client", name
