"""Pick an implementation class by URL scheme: built-ins first, then entry points.

Used for transports (``udp://``, ``zenoh://`` ...) and vehicle plugins (``mavlink+udp://``,
``sim://`` ...). A built-in is named by a ``"module:Class"`` string and its module is imported
only when its scheme is chosen, so optional dependencies (Zenoh, rospy) are imported only by the
drones that use them. Other packages add schemes through an entry-point group, e.g. in their
``pyproject.toml``::

    [project.entry-points."swarmd.transports"]
    mqtt = "swarmd_mqtt:MqttTransport"

A built-in wins a name clash with an entry point. Schemes are case-insensitive.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import re
from collections.abc import Mapping

from swarmd.errors import SwarmdError

__all__ = ["known_schemes", "resolve", "scheme_of"]

_SCHEME = re.compile(r"[a-z][a-z0-9+.-]*\Z")


def scheme_of(url: str) -> str:
    """The lower-cased scheme of ``url`` (``"udp"`` for ``"udp://..."``), or ``""`` if none."""
    scheme, sep, _ = url.partition("://")
    scheme = scheme.lower()
    if not sep or not _SCHEME.match(scheme):
        return ""
    return scheme


def _entry_points(group: str) -> dict[str, list[importlib.metadata.EntryPoint]]:
    found: dict[str, list[importlib.metadata.EntryPoint]] = {}
    for ep in importlib.metadata.entry_points(group=group):
        found.setdefault(ep.name.lower(), []).append(ep)
    return found


def known_schemes(builtins: Mapping[str, str], group: str) -> list[str]:
    """Every scheme available: the built-ins and the entry points of ``group``, sorted."""
    return sorted({s.lower() for s in builtins} | set(_entry_points(group)))


def _load_builtin(
    scheme: str, target: str, error: type[SwarmdError], kind: str, hints: Mapping[str, str]
) -> object:
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        raise error(f"built-in {kind} {scheme!r}: bad target {target!r}, want 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or "?"
        if module_name == missing or module_name.startswith(missing + "."):
            raise error(
                f"built-in {kind} {scheme!r} is not available in this installation "
                f"(module {module_name} not found)"
            ) from exc
        hint = hints.get(scheme, "install the package that provides it")
        raise error(
            f"{kind} {scheme!r} needs the Python module {missing!r}, which is not installed: "
            f"{hint}"
        ) from exc
    try:
        return getattr(module, attr)
    except AttributeError:
        raise error(f"built-in {kind} {scheme!r}: {module_name} has no {attr!r}") from None


def resolve(
    url: str,
    builtins: Mapping[str, str],
    group: str,
    error: type[SwarmdError],
    kind: str,
    hints: Mapping[str, str] | None = None,
) -> type:
    """The class registered for the scheme of ``url``.

    ``builtins`` maps a scheme to ``"module:Class"``; ``group`` is the entry-point group searched
    when the scheme is not built in; ``kind`` names the thing in messages (``"transport"``).
    ``hints`` maps a scheme to what to install when its built-in module needs a missing optional
    dependency (``{"ros": "install Debian's python3-rospy"}``).

    Raises ``error`` when: the URL has no scheme, the scheme is unknown (the message lists the
    known schemes, sorted), the module or one of its dependencies is missing, several packages
    register the scheme, or the target is not a class.
    """
    scheme = scheme_of(url)
    lowered = {k.lower(): v for k, v in builtins.items()}
    if scheme in lowered:
        obj = _load_builtin(scheme, lowered[scheme], error, kind, hints or {})
        origin = lowered[scheme]
    else:
        eps = _entry_points(group)
        candidates = eps.get(scheme, []) if scheme else []
        if not candidates:
            known = ", ".join(sorted(set(lowered) | set(eps))) or "none"
            if not scheme:
                raise error(f"{kind} URL {url!r} has no scheme (like 'name://'); known: {known}")
            raise error(f"unknown {kind} scheme {scheme!r} in {url!r}; known: {known}")
        if len({ep.value for ep in candidates}) > 1:
            values = ", ".join(sorted({ep.value for ep in candidates}))
            raise error(f"{kind} scheme {scheme!r} is registered by several packages: {values}")
        ep = candidates[0]
        origin = f"{ep.value} (entry point in {group})"
        try:
            obj = ep.load()
        except ImportError as exc:
            raise error(f"{kind} {scheme!r}: cannot import {ep.value}: {exc}") from exc
        except AttributeError as exc:
            raise error(f"{kind} {scheme!r}: {ep.value} not found: {exc}") from exc
    if not isinstance(obj, type):
        raise error(f"{kind} {scheme!r}: {origin} is not a class")
    return obj
