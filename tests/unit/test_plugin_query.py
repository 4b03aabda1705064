"""PluginQuery: the URL query parsing every vehicle plugin shares."""

from __future__ import annotations

import pytest

from swarmd.errors import UnknownPluginError
from swarmd.plugins.base import PluginQuery


def test_unknown_keys_are_named_with_the_known_ones() -> None:
    """An unknown query key is refused, naming the URL, the key and the keys that exist."""
    with pytest.raises(UnknownPluginError, match=r"sim://\?bogus=1: unknown sim:// option\(s\) "
                                                 r"bogus \(known: noise, rate\)"):
        PluginQuery("sim://?bogus=1", {"rate", "noise"})


def test_values_are_typed_and_bounded() -> None:
    """num, integer and flag convert the last value and refuse bad ones naming the key."""
    q = PluginQuery("x://h:1/p?rate=10&rate=20&n=3&arm=yes&bad=abc&f=2.5",
                    {"rate", "n", "arm", "bad", "f"})
    assert q.num("rate", 1.0) == 20.0 and q.all("rate") == ["10", "20"]
    assert q.integer("n", 0) == 3 and q.flag("arm") is True and q.flag("missing") is False
    assert q.num("missing", 7.0) == 7.0 and q.parts.path == "/p" and "n" in q
    with pytest.raises(UnknownPluginError, match="bad='abc' is not a number"):
        q.num("bad", 0.0)
    with pytest.raises(UnknownPluginError, match=r"rate must be within 0\.0\.\.15\.0, got 20\.0"):
        q.num("rate", 1.0, 0.0, 15.0)
    with pytest.raises(UnknownPluginError, match="not an integer"):
        q.integer("f", 0)
    with pytest.raises(UnknownPluginError, match="expected true or false"):
        q.flag("bad")
