"""``imr bench model``: parameters, forward GFLOPs, inference / train-step time, peak memory.

One batch of scenes (the ``--raw`` scenarios, repeated cyclically to fill ``--batch-size``):
- parameters; forward FLOPs counted by ``torch.utils.flop_counter.FlopCounterMode`` (one
  multiply-add = 2 FLOPs; matmuls, convolutions, attention kernels only: elementwise ops,
  gathers and softmaxes are not counted) for inference and for one train step (fwd + bwd);
- inference ms: eval mode, ``no_grad``, median of ``--repeat`` after ``--warmup`` calls;
- train-step ms: forward + `imr.training.loss.compute_loss` + backward + AdamW step, median;
- throughput: scenes per second of the train step and of inference (batch / median time),
  the figure to compare across configs and batch sizes;
- with each, the median process CPU time per call (all threads), a load-robust estimate on
  a shared machine (see `median_times`);
- peak memory: on CPU the process's peak RSS (``ru_maxrss``, monotone, so the train-step
  figure includes the inference one), with its growth over the RSS before the model ran;
  on CUDA ``torch.cuda.max_memory_allocated`` per phase; inference is measured first, before
  anything runs with gradients on, and the FLOP-counting passes run last (see `measure`);
- the machine's float32 (and, with ``--precision bf16``, bf16) matmul GFLOP/s measured in the
  same run (2048 x 2048, median), at its start (the peak used for achieved / peak of
  inference and train step) and again at its end: on a shared machine a large gap between
  the two says the load changed during the run.
``--compile decoder_layers`` compiles each decoder interaction layer first (the measured
alternative to eager mode; docs/benchmarks.md). ``--profile`` adds the top ops
(torch.profiler, self time) and the forward time of the model's sub-modules (forward hooks)
of one inference and one train step, and the number of aten ops each sub-module dispatches in
a forward (`module_op_counts`).
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import statistics
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from imr.batch import Batch
from imr.bench.common import add_config_arguments, model_config, read_scenes
from imr.io import write_json
from imr.data.dataset import collate
from imr.training.loss import LossConfig, compute_loss
from imr.model import IMR
from imr.model.blocks import InteractionLayer
from imr.training.optim import build_optimizer
from imr.paths import shared_data_dir

MATMUL_SIZE = 2048
MATMUL_REPEAT = 5


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def median_times(fn: Callable[[], object], repeat: int, device: torch.device,
                 warmup: int = 1) -> tuple[float, float]:
    """``(wall, cpu)``: median wall time and median process CPU time (all threads, user +
    system) of ``fn()`` over ``repeat`` calls after ``warmup`` calls. On a CPU shared with
    other jobs the wall time grows with their load; the CPU time much less (spinning
    OpenMP threads still inflate it), so ``cpu / threads`` estimates the unloaded wall time."""
    for _ in range(warmup):
        fn()
    _sync(device)
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def median_seconds(fn: Callable[[], object], repeat: int, device: torch.device,
                   warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeat`` calls after ``warmup`` calls."""
    return median_times(fn, repeat, device, warmup)[0]


def matmul_gflops(device: torch.device, dtype: torch.dtype = torch.float32,
                  n: int = MATMUL_SIZE, repeat: int = MATMUL_REPEAT) -> float:
    """Measured ``n x n`` matmul throughput in GFLOP/s (2 n^3 FLOPs per product)."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    sec = median_seconds(lambda: a @ b, repeat, device)
    return 2 * n ** 3 / sec / 1e9


def peak_rss_gb() -> float:
    """Peak resident set size of this process so far (Linux ``ru_maxrss`` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def fill_batch(scenes: list, batch_size: int | None) -> Batch:
    """Collate ``scenes`` repeated cyclically to ``batch_size`` (all of them if None)."""
    n = len(scenes) if batch_size is None else batch_size
    return collate([scenes[i % len(scenes)] for i in range(n)])


class Bench:
    """The model, its optimiser and one batch on one device, with the steps to time."""

    def __init__(self, model: IMR, batch: Batch, device: torch.device, precision: str) -> None:
        self.model, self.batch, self.device, self.precision = model, batch, device, precision
        self.loss_cfg = LossConfig()
        self.opt = build_optimizer(model, lr=5e-4, weight_decay=0.1, betas=(0.9, 0.999), eps=1e-8)
        self.last_loss = float("nan")

    def infer(self, grad: bool = False) -> None:
        """One eval-mode forward (``no_grad`` unless ``grad``)."""
        self.model.eval()
        with torch.set_grad_enabled(grad), _autocast(self.device, self.precision):
            self.model(self.batch)

    def train_step(self) -> None:
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        with _autocast(self.device, self.precision):
            pred = self.model(self.batch)
        loss = compute_loss(pred, self.batch, self.loss_cfg)["loss"]
        loss.backward()
        self.opt.step()
        self.last_loss = float(loss.detach())

    def flops(self, fn: Callable[[], None]) -> int:
        counter = FlopCounterMode(display=False)
        with counter:
            fn()
        return int(counter.get_total_flops())


def submodules(model: torch.nn.Module, depth: int) -> Iterator[tuple[str, torch.nn.Module]]:
    """``(name, module)`` of every sub-module under fewer than ``depth`` dots (the root excluded):
    the modules `module_times` and `module_op_counts` report on."""
    return ((n, m) for n, m in model.named_modules() if n and n.count(".") < depth)


def module_times(model: torch.nn.Module, fn: Callable[[], None], depth: int = 2
                 ) -> list[tuple[str, float]]:
    """Forward seconds of every sub-module up to ``depth`` dots deep during ``fn()``, sorted."""
    times: dict[str, float] = defaultdict(float)
    handles, starts = [], {}
    for name, mod in submodules(model, depth):

        def pre(_m, _x, name=name):
            starts[name] = time.perf_counter()

        def post(_m, _x, _y, name=name):
            times[name] += time.perf_counter() - starts.pop(name, time.perf_counter())

        handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    try:
        fn()
    finally:
        for h in handles:
            h.remove()
    return sorted(times.items(), key=lambda kv: -kv[1])


class _OpCounter(TorchDispatchMode):
    """Counts the aten ops dispatched below autograd, each under the innermost open module."""

    def __init__(self, stack: list[str]) -> None:
        super().__init__()
        self.stack, self.counts = stack, Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[self.stack[-1]] += 1
        return func(*args, **(kwargs or {}))


def module_op_counts(model: torch.nn.Module, fn: Callable[[], None], depth: int = 2
                     ) -> list[tuple[str, int]]:
    """Aten ops dispatched by the forward passes of ``fn()``, per sub-module up to ``depth``
    dots deep, each op counted once under the innermost such module ("" = outside any), sorted.

    On a small model the number of ops, not their FLOPs, bounds a CPU step (each costs
    microseconds of dispatch); views count too."""
    stack = [""]

    def enter(_m, _x, name: str) -> None:
        stack.append(name)

    def leave(_m, _x, _y) -> None:  # returns None: the module's output is kept
        stack.pop()

    handles = []
    for name, mod in submodules(model, depth):
        handles += [mod.register_forward_pre_hook(lambda m, x, name=name: enter(m, x, name)),
                    mod.register_forward_hook(leave)]
    counter = _OpCounter(stack)
    try:
        with counter:
            fn()
    finally:
        for h in handles:
            h.remove()
    return counter.counts.most_common()


def profile(bench: Bench, top: int) -> dict:
    """Top ops by self time and sub-module forward times (one pass each of inference and a
    train step, profiler and module hooks together)."""
    out = {}
    for phase, fn in (("inference", bench.infer), ("train_step", bench.train_step)):
        with torch.profiler.profile() as prof:
            mods = module_times(bench.model, fn)
        ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in ops) or 1
        out[phase] = {
            "ops": [(e.key, e.self_cpu_time_total / 1e3, e.self_cpu_time_total / total, e.count)
                    for e in ops[:top]],
            "modules": [(n, s * 1e3) for n, s in mods[:top]],
        }
    ops = module_op_counts(bench.model, lambda: bench.infer(grad=True))
    out["forward_ops"] = {"total": sum(c for _, c in ops), "modules": ops[:top]}
    return out


def _peak_memory_gb(device: torch.device) -> float:
    """CUDA: ``max_memory_allocated`` since the last reset; CPU: the process's peak RSS."""
    return torch.cuda.max_memory_allocated(device) / 1e9 if device.type == "cuda" else peak_rss_gb()


def _reset_peak_memory(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def measure(bench: Bench, repeat: int, warmup: int) -> dict:
    """Times, peak memory and FLOPs of inference and of a train step, in this order:

    1. inference (timed, then its peak memory), before anything runs with gradients on: the
       CPU peak RSS is monotone, so a grad-on forward before it (which stores activations,
       all of them without checkpointing) would be reported as inference memory;
    2. train step (timed, then its peak memory and the loss of the last timed step);
    3. the FLOP-counting passes (a grad-on forward and one train step under
       ``FlopCounterMode``), last, so that the counter's bookkeeping is in no figure above.
    """
    device = bench.device
    res: dict = {}
    _reset_peak_memory(device)
    res["infer_s"], res["infer_cpu_s"] = median_times(bench.infer, repeat, device, warmup)
    res["infer_mem_gb"] = _peak_memory_gb(device)
    _reset_peak_memory(device)
    res["train_s"], res["train_cpu_s"] = median_times(bench.train_step, repeat, device, warmup)
    res["train_mem_gb"] = _peak_memory_gb(device)
    res["loss"] = bench.last_loss
    # FlopCounterMode's module tracker fails on views of parameters made under no_grad
    # (requires_grad without grad_fn), so the forward is counted with grad on: same FLOPs
    res["fwd_gflop"] = bench.flops(lambda: bench.infer(grad=True)) / 1e9
    res["train_gflop"] = bench.flops(bench.train_step) / 1e9
    return res


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--raw", type=Path, default=None,
                        help="folder of AV2 scenario folders, or a scene cache (imr prep output, any source)"
                             " (default: shared data av2/train)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="scenes per batch; scenes are repeated to fill it (default: all)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--precision", choices=("32", "bf16"), default="32",
                        help="32 = float32; bf16 = bfloat16 autocast (loss stays float32)")
    parser.add_argument("--repeat", type=int, default=3, help="timed repetitions (median)")
    parser.add_argument("--warmup", type=int, default=1,
                        help="untimed calls before each timing")
    parser.add_argument("--scenes", type=int, default=None, help="use only the first N scenes")
    parser.add_argument("--sample", type=int, default=None, metavar="N",
                        help="use N scenes drawn at random (seeded by --seed) from a scene cache "
                             "instead of the first ones: a typical training batch of ETH/UCY windows, "
                             "whose first windows all come from one small file")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0, help="weight-init seed")
    parser.add_argument("--compile", choices=("none", "decoder_layers"), default="none",
                        help="decoder_layers: torch.compile (static shapes) each decoder interaction "
                             "layer; the first warm-up call pays the compilation")
    parser.add_argument("--profile", type=int, default=0, metavar="TOP",
                        help="also print the TOP ops and sub-modules by time (torch.profiler)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    if args.repeat < 1 or args.warmup < 0 or any(
            x is not None and x < 1 for x in (args.batch_size, args.scenes, args.sample)):
        raise ValueError("--repeat, --batch-size, --scenes and --sample must be >= 1, --warmup >= 0")
    if args.sample is not None and args.scenes is not None:
        raise ValueError("give --scenes (the first N) or --sample (N at random), not both")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but torch sees no CUDA device")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    raw = Path(args.raw) if args.raw is not None else shared_data_dir() / "av2" / "train"
    cfg, where = model_config(args.config, args.overrides)
    scenes = read_scenes(raw, args.scenes, sample=args.sample, seed=args.seed)  # FileNotFoundError: one line
    batch = fill_batch(scenes, args.batch_size).to(device)
    rss0 = peak_rss_gb()
    torch.manual_seed(args.seed)
    model = IMR(cfg).to(device)
    if args.compile == "decoder_layers":
        if args.warmup < 1:
            raise ValueError("--compile needs --warmup >= 1 (the first call compiles)")
        for module in model.modules():
            if isinstance(module, InteractionLayer):
                module.compile(dynamic=False)
    bench = Bench(model, batch, device, args.precision)
    res: dict = {
        "config": where, "device": str(device), "precision": args.precision, "compile": args.compile,
        "threads": torch.get_num_threads(), "repeat": args.repeat, "warmup": args.warmup,
        "scenes": len(scenes), "batch": batch.num_scenes,
        "agents": int(batch.agent_mask.shape[1]), "polygons": int(batch.polygon_valid.shape[1]),
        "params": sum(p.numel() for p in model.parameters()),
    }
    res["matmul_gflops_fp32"] = matmul_gflops(device)
    if args.precision == "bf16":
        res["matmul_gflops_bf16"] = matmul_gflops(device, torch.bfloat16)
    peak = res.get("matmul_gflops_bf16", res["matmul_gflops_fp32"])
    res.update(measure(bench, args.repeat, args.warmup))
    res["matmul_gflops_fp32_end"] = matmul_gflops(device)
    res["rss_before_gb"] = rss0 if device.type == "cpu" else None
    res["infer_util"] = res["fwd_gflop"] / res["infer_s"] / peak
    res["train_scenes_per_s"] = batch.num_scenes / res["train_s"]
    res["infer_scenes_per_s"] = batch.num_scenes / res["infer_s"]
    res["train_util"] = res["train_gflop"] / res["train_s"] / peak
    print_table(res)
    if args.profile:
        res["profile"] = prof = profile(bench, args.profile)
        print_profile(prof)
    if args.json is not None:
        write_json(args.json, res)
    return 0


def print_table(r: dict) -> None:
    mem = "peak RSS" if r["device"] == "cpu" else "max_memory_allocated"
    print(f"imr bench model: config from {r['config']}")
    print(f"device {r['device']} ({r['threads']} threads), precision {r['precision']}, batch "
          f"{r['batch']} scenes ({r['scenes']} distinct), A={r['agents']}, P={r['polygons']}")
    print(f"{'parameters':<26}{r['params'] / 1e6:>10.2f} M")
    print(f"{'matmul fp32 (2048^2)':<26}{r['matmul_gflops_fp32']:>10.1f} GFLOP/s "
          f"(end of run: {r['matmul_gflops_fp32_end']:.1f})")
    if "matmul_gflops_bf16" in r:
        print(f"{'matmul bf16 (2048^2)':<26}{r['matmul_gflops_bf16']:>10.1f} GFLOP/s")
    print(f"{'':<26}{'GFLOP':>10}{'ms':>12}{'GFLOP/s':>10}{'of peak':>9}{mem:>24}")
    extra = f" (+{r['infer_mem_gb'] - r['rss_before_gb']:.2f})" if r["rss_before_gb"] else ""
    print(f"{'inference (eval, no_grad)':<26}{r['fwd_gflop']:>10.1f}{r['infer_s'] * 1e3:>12.1f}"
          f"{r['fwd_gflop'] / r['infer_s']:>10.1f}{r['infer_util']:>9.1%}"
          f"{r['infer_mem_gb']:>14.2f} GB{extra}")
    extra = f" (+{r['train_mem_gb'] - r['rss_before_gb']:.2f})" if r["rss_before_gb"] else ""
    print(f"{'train step (fwd+bwd+AdamW)':<26}{r['train_gflop']:>10.1f}{r['train_s'] * 1e3:>12.1f}"
          f"{r['train_gflop'] / r['train_s']:>10.1f}{r['train_util']:>9.1%}"
          f"{r['train_mem_gb']:>14.2f} GB{extra}")
    print(f"process CPU time per call (all {r['threads']} threads): inference "
          f"{r['infer_cpu_s'] * 1e3:.1f} ms, train step {r['train_cpu_s'] * 1e3:.1f} ms")
    print(f"throughput: train step {r['train_scenes_per_s']:.2f} scenes/s, inference "
          f"{r['infer_scenes_per_s']:.2f} scenes/s (batch of {r['batch']})")
    print(f"train-step loss {r['loss']:.4f}")


def print_profile(prof: dict) -> None:
    for phase, p in prof.items():
        if phase == "forward_ops":
            print(f"\nforward (grad on): {p['total']} dispatched aten ops, by innermost sub-module")
            for name, count in p["modules"]:
                print(f"  {count:10d}  {name or '(outside sub-modules)'}")
            continue
        print(f"\n{phase}: top ops by self time")
        for key, ms, share, count in p["ops"]:
            print(f"  {ms:10.1f} ms {share:6.1%} {count:>7}x  {key}")
        print(f"{phase}: sub-module forward time (nested: parents include children)")
        for name, ms in p["modules"]:
            print(f"  {ms:10.1f} ms  {name}")
