"""The URL-scheme registry: built-ins imported lazily, entry points, clear errors."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import textwrap
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmd.errors import SwarmdError, UnknownPluginError, UnknownTransportError
from swarmd.registry import known_schemes, resolve, scheme_of

GROUP = "swarmd.test_registry"


class FakeTransport:
    """A class an entry point can name."""


class OtherFake:
    """Another one, for clashes."""


not_a_class = 42


def ep(name: str, target: str, group: str = GROUP) -> importlib.metadata.EntryPoint:
    return importlib.metadata.EntryPoint(name=name, value=f"{__name__}:{target}", group=group)


@pytest.fixture
def entry_points(monkeypatch: pytest.MonkeyPatch) -> list[importlib.metadata.EntryPoint]:
    """Entry points the registry will see (importlib.metadata.entry_points patched)."""
    registered: list[importlib.metadata.EntryPoint] = []

    def fake(*, group: str) -> importlib.metadata.EntryPoints:
        return importlib.metadata.EntryPoints(e for e in registered if e.group == group)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)
    return registered


@pytest.fixture
def module_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A directory on sys.path for throw-away modules; they are unloaded afterwards."""
    monkeypatch.syspath_prepend(str(tmp_path))
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        if name.startswith("regmod_"):
            del sys.modules[name]


def make_module(directory: Path, body: str) -> str:
    name = f"regmod_{uuid.uuid4().hex}"
    (directory / f"{name}.py").write_text(textwrap.dedent(body))
    return name


def test_unknown_scheme_lists_builtins_and_entry_points_sorted(
    entry_points: list[importlib.metadata.EntryPoint],
) -> None:
    """An unknown scheme raises the given error listing every known scheme in sorted order."""
    entry_points.append(ep("mqtt", "FakeTransport"))
    builtins = {"udp": "x:Y", "memory": "x:Y"}
    with pytest.raises(UnknownTransportError) as info:
        resolve("pigeon://loft", builtins, GROUP, UnknownTransportError, "transport")
    message = str(info.value)
    assert "'pigeon'" in message
    assert message.endswith("known: memory, mqtt, udp")
    assert known_schemes(builtins, GROUP) == ["memory", "mqtt", "udp"]


def test_the_error_type_is_the_callers(entry_points: list[importlib.metadata.EntryPoint]) -> None:
    """resolve raises exactly the error class it is given (here the plugin one)."""
    with pytest.raises(UnknownPluginError, match="vehicle plugin"):
        resolve("nope://", {}, GROUP, UnknownPluginError, "vehicle plugin")


@pytest.mark.parametrize("url", ["127.0.0.1:5000", "localhost:5000", "", "://x", "1abc://x"])
def test_url_without_a_scheme_is_an_error(
    url: str, entry_points: list[importlib.metadata.EntryPoint]
) -> None:
    """A URL with no valid 'scheme://' prefix is refused, saying so."""
    with pytest.raises(UnknownTransportError, match="no scheme"):
        resolve(url, {"udp": "x:Y"}, GROUP, UnknownTransportError, "transport")


def test_scheme_of_lowercases_and_allows_plus() -> None:
    """scheme_of() extracts the case-folded scheme, including compound ones like mavlink+udp."""
    assert scheme_of("UDP://h:1") == "udp"
    assert scheme_of("mavlink+udp://:14540") == "mavlink+udp"
    assert scheme_of("no-scheme") == ""


def test_builtin_is_imported_only_when_chosen(module_dir: Path) -> None:
    """A built-in's module is imported when its scheme is resolved, and not before."""
    chosen = make_module(module_dir, "class Chosen: pass\n")
    other = make_module(module_dir, "class Other: pass\n")
    builtins = {"chosen": f"{chosen}:Chosen", "other": f"{other}:Other"}
    assert chosen not in sys.modules and other not in sys.modules
    cls = resolve("CHOSEN://anything", builtins, GROUP, UnknownTransportError, "transport")
    assert cls.__name__ == "Chosen"
    assert chosen in sys.modules
    assert other not in sys.modules


def test_transport_modules_stay_unimported_in_a_fresh_interpreter() -> None:
    """Choosing memory:// in a fresh process imports neither the UDP module nor zenoh."""
    code = (
        "import sys\n"
        "from swarmd.transports.base import transport_class\n"
        "transport_class('memory://bus')\n"
        "print(sorted(m for m in ('swarmd.transports.udp', 'swarmd.transports.memory',"
        " 'swarmd.transports.zenoh', 'zenoh', 'rospy') if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "['swarmd.transports.memory']"


def test_entry_point_joins_the_registry(entry_points: list[importlib.metadata.EntryPoint]) -> None:
    """A class registered through the entry-point group is found by its scheme."""
    entry_points.append(ep("fake", "FakeTransport"))
    assert resolve("fake://x", {}, GROUP, UnknownTransportError, "transport") is FakeTransport
    assert resolve("FAKE://x", {}, GROUP, UnknownTransportError, "transport") is FakeTransport


def test_entry_points_of_other_groups_are_ignored(
    entry_points: list[importlib.metadata.EntryPoint],
) -> None:
    """Only the requested group is searched."""
    entry_points.append(ep("fake", "FakeTransport", group="someone.else"))
    with pytest.raises(UnknownTransportError, match="unknown transport scheme 'fake'"):
        resolve("fake://x", {}, GROUP, UnknownTransportError, "transport")


def test_builtin_wins_a_clash(
    entry_points: list[importlib.metadata.EntryPoint], module_dir: Path
) -> None:
    """When a built-in and an entry point share a scheme, the built-in is used."""
    builtin = make_module(module_dir, "class Builtin: pass\n")
    entry_points.append(ep("udp", "FakeTransport"))
    cls = resolve("udp://x", {"udp": f"{builtin}:Builtin"}, GROUP, UnknownTransportError, "t")
    assert cls.__name__ == "Builtin"


def test_two_packages_claiming_a_scheme_is_an_error(
    entry_points: list[importlib.metadata.EntryPoint],
) -> None:
    """Two different entry points for one scheme are refused, naming both."""
    entry_points += [ep("dup", "FakeTransport"), ep("dup", "OtherFake")]
    with pytest.raises(UnknownTransportError, match="several") as info:
        resolve("dup://x", {}, GROUP, UnknownTransportError, "transport")
    assert "FakeTransport" in str(info.value) and "OtherFake" in str(info.value)


def test_entry_point_must_name_a_class(entry_points: list[importlib.metadata.EntryPoint]) -> None:
    """An entry point that loads something other than a class is refused."""
    entry_points.append(ep("num", "not_a_class"))
    with pytest.raises(UnknownTransportError, match="not a class"):
        resolve("num://x", {}, GROUP, UnknownTransportError, "transport")


def test_broken_entry_point_is_reported(entry_points: list[importlib.metadata.EntryPoint]) -> None:
    """An entry point whose target is missing raises the registry's error, not AttributeError."""
    entry_points.append(ep("gone", "NoSuchClass"))
    with pytest.raises(UnknownTransportError, match="gone"):
        resolve("gone://x", {}, GROUP, UnknownTransportError, "transport")


def test_missing_optional_dependency_names_what_to_install(module_dir: Path) -> None:
    """A built-in whose module needs an absent package says which one and how to get it."""
    needy = make_module(module_dir, "import swarmd_absent_dependency_xyz\nclass T: pass\n")
    with pytest.raises(UnknownTransportError) as info:
        resolve(
            "needy://x",
            {"needy": f"{needy}:T"},
            GROUP,
            UnknownTransportError,
            "transport",
            hints={"needy": "pip install 'swarmd[needy]'"},
        )
    message = str(info.value)
    assert "swarmd_absent_dependency_xyz" in message
    assert "pip install 'swarmd[needy]'" in message


def test_missing_builtin_module_is_reported(module_dir: Path) -> None:
    """A built-in whose own module is absent is reported as unavailable."""
    with pytest.raises(SwarmdError, match="not available"):
        resolve("ghost://", {"ghost": "regmod_ghost_absent:G"}, GROUP, SwarmdError, "transport")


def test_builtin_target_without_class_is_reported(module_dir: Path) -> None:
    """A built-in naming a class its module lacks raises the registry's error."""
    empty = make_module(module_dir, "")
    with pytest.raises(UnknownTransportError, match="has no 'Missing'"):
        resolve("e://", {"e": f"{empty}:Missing"}, GROUP, UnknownTransportError, "transport")
