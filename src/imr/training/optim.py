"""AdamW parameter groups and the learning-rate schedule (the one place they are decided).

Weight decay is decided by the module that owns a parameter, never by its name:

- ``nn.Linear``, convolutions, ``nn.Bilinear``, ``nn.MultiheadAttention``, recurrent layers:
  their weight matrices decay (``weight``, ``in_proj_weight``, ``weight_ih_l0``, ...), their
  biases do not;
- normalisation layers (LayerNorm, BatchNorm, GroupNorm, RMSNorm, ...) and ``nn.Embedding``
  tables: nothing decays;
- any other module that holds a bare ``nn.Parameter`` declares it, in the class attribute
  ``no_weight_decay`` (learned embeddings, frequencies, tokens: e.g. the decoder's mode
  embedding) or ``weight_decay_params`` (a bare weight matrix that should decay). An
  undeclared bare parameter is an error that names it, so a new parameter is never decayed
  or spared by accident.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

_NORM_TYPES: tuple[type[nn.Module], ...] = (
    nn.LayerNorm,
    nn.GroupNorm,
    nn.LocalResponseNorm,
    nn.modules.batchnorm._NormBase,  # BatchNorm*, InstanceNorm*, SyncBatchNorm
    *((nn.RMSNorm,) if hasattr(nn, "RMSNorm") else ()),
)
_EMBEDDING_TYPES: tuple[type[nn.Module], ...] = (nn.Embedding, nn.EmbeddingBag)
_WEIGHT_TYPES: tuple[type[nn.Module], ...] = (
    nn.Linear,
    nn.Bilinear,
    nn.modules.conv._ConvNd,
    nn.MultiheadAttention,
    nn.RNNBase,  # LSTM, GRU, RNN
)


class UndeclaredParameterError(ValueError):
    """A bare parameter on a custom module that declares no weight-decay rule for it."""


def decays(module: nn.Module, name: str, param: nn.Parameter) -> bool:
    """Whether ``param``, registered on ``module`` under its own (undotted) ``name``, decays.

    Raises `UndeclaredParameterError` for a bare parameter of a custom module that lists it
    in neither ``no_weight_decay`` nor ``weight_decay_params``.
    """
    if isinstance(module, _NORM_TYPES + _EMBEDDING_TYPES):
        return False
    if isinstance(module, _WEIGHT_TYPES):
        return "weight" in name  # weight / in_proj_weight / weight_ih_l0; never a bias
    if name in getattr(module, "no_weight_decay", ()):
        return False
    if name in getattr(module, "weight_decay_params", ()):
        return True
    raise UndeclaredParameterError(
        f"{type(module).__name__}.{name} (shape {tuple(param.shape)}) is a bare parameter "
        "with no weight-decay rule: list it in the class attribute `no_weight_decay` "
        "(embeddings, tokens, frequencies, scales) or `weight_decay_params` (weight matrices)"
    )


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups ``[decay, no_decay]`` covering every trainable parameter exactly once.

    Each group is ``{"params": [...], "weight_decay": float, "names": [dotted names]}``.
    A parameter shared by several modules is placed by its first owner.
    """
    decay: dict[int, tuple[str, nn.Parameter]] = {}
    no_decay: dict[int, tuple[str, nn.Parameter]] = {}
    for module_name, module in model.named_modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in decay or id(p) in no_decay:
                continue
            full = f"{module_name}.{name}" if module_name else name
            (decay if decays(module, name, p) else no_decay)[id(p)] = (full, p)
    groups = []
    for members, wd in ((decay, weight_decay), (no_decay, 0.0)):
        groups.append(
            {
                "params": [p for _, p in members.values()],
                "weight_decay": wd,
                "names": [n for n, _ in members.values()],
            }
        )
    return groups


def warmup_cosine(
    total_steps: int, warmup_steps: int, base_lr: float, eta_min: float, cosine: bool = True
) -> Callable[[int], float]:
    """LambdaLR factor: linear warm-up over ``warmup_steps``, then cosine from ``base_lr`` to
    ``eta_min`` at ``total_steps`` (or constant if ``cosine`` is False)."""
    floor = eta_min / base_lr if base_lr > 0 else 0.0

    def factor(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return (step + 1) / warmup_steps
        if not cosine:
            return 1.0
        span = max(1, total_steps - warmup_steps)
        progress = min(1.0, (step - warmup_steps) / span)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


FUSED_ADAMW_DEVICES = ("cpu", "cuda")
"""Device types whose fused AdamW kernel `build_optimizer` uses (others take the per-tensor loop)."""


def build_optimizer(model: nn.Module, lr: float, weight_decay: float, betas: tuple[float, float],
                    eps: float) -> torch.optim.AdamW:
    """AdamW over `param_groups` (decay only where `decays` says so).

    The fused kernel where every parameter's device has one (CPU and CUDA do): the same update
    in one pass over each parameter instead of a dozen elementwise ops; on the paper config's
    21.6 M parameters, one thread, 38 ms a step against the per-tensor loop's 118 ms
    (docs/benchmarks.md, "AdamW")."""
    groups = param_groups(model, weight_decay)
    params = [p for g in groups for p in g["params"]]
    fused = bool(params) and all(p.is_floating_point() and p.device.type in FUSED_ADAMW_DEVICES for p in params)
    return torch.optim.AdamW(groups, lr=lr, betas=betas, eps=eps, fused=fused or None)
