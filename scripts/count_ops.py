"""Count the tensor operations that launch work in one inference and one train step of the
paper config (configs/av2.yaml) on the two shared AV2 train scenarios: the kernel-launch
figure of the H100 estimate in docs/benchmarks.md ("GPU"). From the repository root:

    .venv/bin/python scripts/count_ops.py
"""

from __future__ import annotations

from pathlib import Path

import torch

from imr.bench.common import model_config, read_scenes
from imr.bench.model import Bench, fill_batch
from imr.model import IMR
from imr.paths import shared_data_dir

# aten ops that only make views or aliases, or only dispatch to other aten ops
NO_WORK = {
    "aten::view", "aten::as_strided", "aten::t", "aten::transpose", "aten::reshape",
    "aten::empty", "aten::empty_strided", "aten::unsqueeze", "aten::squeeze", "aten::expand",
    "aten::select", "aten::slice", "aten::permute", "aten::unflatten", "aten::flatten",
    "aten::detach", "aten::alias", "aten::_unsafe_view", "aten::unbind", "aten::split",
    "aten::split_with_sizes", "aten::narrow", "aten::resize_", "aten::lift_fresh",
    "aten::result_type", "aten::_reshape_alias", "aten::contiguous", "aten::linear",
    "aten::matmul", "aten::to", "aten::_to_copy", "aten::dropout", "aten::einsum",
    "aten::item", "aten::_local_scalar_dense", "aten::is_nonzero", "aten::chunk",
    "aten::broadcast_tensors", "aten::expand_as", "aten::view_as", "aten::type_as",
}


def top_level_ops(fn) -> int:
    """aten ops called from outside another aten op during ``fn()``, minus `NO_WORK`."""
    with torch.profiler.profile() as prof:
        fn()
    return sum(1 for e in prof.events()
               if e.name.startswith("aten::") and e.name not in NO_WORK
               and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")))


def main() -> None:
    torch.set_num_threads(2)
    cfg, _ = model_config(Path("configs/av2.yaml"), [])
    batch = fill_batch(read_scenes(shared_data_dir() / "av2" / "train"), None)
    torch.manual_seed(0)
    bench = Bench(IMR(cfg), batch, torch.device("cpu"), "32")
    bench.train_step()  # warm-up
    print("inference: ops that launch work:", top_level_ops(bench.infer))
    print("train step: ops that launch work:", top_level_ops(bench.train_step))


if __name__ == "__main__":
    main()
