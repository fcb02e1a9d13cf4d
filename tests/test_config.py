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


def test_float_written_without_a_dot_is_a_number():
    from imr.training.run_config import OptimConfig

    cfg = from_dict(OptimConfig, apply_overrides({}, ["lr=1e-3", "eta_min=-0e-4"]))  # YAML 1.1: strings
    assert cfg.lr == 1e-3 and cfg.eta_min == 0.0
    with pytest.raises(ConfigError, match="optim.lr=-0.001: must be > 0"):
        from_dict(OptimConfig, apply_overrides({}, ["lr=-1e-3"]))
    with pytest.raises(ConfigError, match="expected a number"):
        from_dict(OptimConfig, apply_overrides({}, ["lr=fast"]))
