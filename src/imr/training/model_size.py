"""`ModelSize`: the widths and depths of a reduced IMR model, typed and written once.

`TINY_MODEL` is the model of the tests, of ``imr demo --quick`` and of the ``tiny`` experiment
budget (a CPU step in well under a second); `SMALL_MODEL` and `FULL_MODEL` are the ``small`` and
``full`` budgets' (`imr.experiments.budgets`). A size sets a subset of the fields of
`imr.model.config.ModelConfig`; `ModelSize.overrides` writes it as the ``model.<field>=<value>``
overrides a `RunConfig` takes, `ModelSize.fields` as keyword arguments of ``ModelConfig``. This
module imports nothing heavy, so that CLI argument parsing can use it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class ModelSize:
    """The size fields of `ModelConfig` that a reduced model sets (the rest keep their defaults)."""

    hidden_dim: int
    """D: width of every token"""
    num_heads: int
    """attention heads"""
    head_dim: int
    """width of one head"""
    num_freq_bands: int
    """learned Fourier frequencies per continuous relative feature"""
    ffn_ratio: int
    """FFN hidden width = ffn_ratio * hidden_dim"""
    num_iterations: int
    """N: decoder iterations"""
    num_layers_per_block: int
    """L: layers per decoder block"""
    num_agent_layers: int
    """agent encoder layers"""

    def fields(self) -> dict[str, int]:
        """``{field: value}``, keyword arguments of `ModelConfig`."""
        return asdict(self)

    def overrides(self) -> tuple[str, ...]:
        """``("model.hidden_dim=16", ...)``: the RunConfig overrides, in field order."""
        return model_overrides(**self.fields())


def model_overrides(**fields: object) -> tuple[str, ...]:
    """``model.<field>=<value>`` RunConfig overrides of ``fields`` (unknown names fail when applied)."""
    return tuple(f"model.{k}={v}" for k, v in fields.items())


TINY_MODEL = ModelSize(hidden_dim=16, num_heads=2, head_dim=8, num_freq_bands=4, ffn_ratio=2, num_iterations=2,
                       num_layers_per_block=1, num_agent_layers=1)
SMALL_MODEL = ModelSize(hidden_dim=32, num_heads=4, head_dim=8, num_freq_bands=16, ffn_ratio=2, num_iterations=3,
                        num_layers_per_block=1, num_agent_layers=1)
FULL_MODEL = ModelSize(hidden_dim=64, num_heads=4, head_dim=16, num_freq_bands=32, ffn_ratio=4, num_iterations=6,
                       num_layers_per_block=2, num_agent_layers=1)
