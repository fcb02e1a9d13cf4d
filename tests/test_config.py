from dataclasses import dataclass, field

import pytest

from imr.config import ConfigError, apply_overrides, from_dict


@dataclass(frozen=True)
class Inner:
    width: int = 4
    """hidden width"""
    rate: float = 0.1


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)


def test_nested_and_override():
    cfg = from_dict(Outer, apply_overrides({"inner": {"width": 8}}, ["inner.rate=0.5", "name=y"]))
    assert cfg == Outer(name="y", inner=Inner(width=8, rate=0.5))


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match="inner.widht"):
        from_dict(Outer, {"inner": {"widht": 8}})


def test_wrong_type():
    with pytest.raises(ConfigError, match="inner.width"):
        from_dict(Outer, {"inner": {"width": "eight"}})
