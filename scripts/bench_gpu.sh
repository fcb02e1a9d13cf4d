#!/usr/bin/env bash
# The GPU figures of issue 3 / docs/benchmarks.md in one run: the paper config
# (configs/av2.yaml) at the paper's batch of 32 scenes (the shared real AV2 scenarios
# repeated), bf16 autocast as shipped (encoder checkpointed, decoder blocks kept), with
# the decoder blocks checkpointed too, without checkpointing, plus float32.
# Prints the tables and writes JSON next to them.
#
#   scripts/bench_gpu.sh [OUT_DIR]      (default: bench_gpu/)
#
# Needs a CUDA GPU and the project set up (make setup); reads ../shared/data or
# $IMR_SHARED_DATA. Each run: parameters, forward GFLOP, inference and train-step ms,
# peak GPU memory (torch.cuda.max_memory_allocated) and the bf16/fp32 matmul peak.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-bench_gpu}"
mkdir -p "$out"
imr=.venv/bin/imr
[ -x "$imr" ] || imr=imr
command -v nvidia-smi >/dev/null || { echo "bench_gpu.sh: no nvidia-smi; this needs a CUDA GPU" >&2; exit 2; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
run() {  # name, extra args...
  local name=$1; shift
  echo "== $name: imr bench model $*"
  # a run that runs out of memory is reported and the next one still runs
  "$imr" bench model --config configs/av2.yaml --device cuda --batch-size 32 \
      --json "$out/$name.json" "$@" 2>&1 | tee "$out/$name.txt" || echo "== $name FAILED (see $out/$name.txt)"
}
run b32_bf16_ckpt --precision bf16
run b32_bf16_ckpt_all --precision bf16 --set model.activation_checkpointing=all
run b32_bf16_nockpt --precision bf16 --set model.activation_checkpointing=none
run b32_fp32_ckpt --precision 32
run b2_bf16 --precision bf16 --batch-size 2
echo "wrote $out/"
