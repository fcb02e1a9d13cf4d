#!/bin/bash
# Run ETH/UCY jobs one after another, one torch thread each, from this checkout, recording every
# finished run in a run ledger (so a queue cut off at the end of a sitting resumes in the next:
# the ledger's runs are reused, a half-done run resumes from its last.ckpt if OUT survived).
# Start two queues side by side on a 2-core machine. From the repository root:
#
#   scripts/eth_queue.sh runs/eth results/ledger eth_ucy:hotel:1 abl:zara1:anchor=mixed ...
#
# A job is eth_ucy:<scene>:<seed> (one headline run; seeds joined by commas, eth_ucy:zara1:0,1,2,
# run the missing ones and then the seed ensemble of those whose folders are in OUT or whose
# ensemble the ledger holds) or abl:<scene>:<variant>[:<seed>] (one eth_ablation variant, around
# the shipped mode loss; seed 0 unless given, e.g. abl:univ:anchor=none:1). Each job's output
# goes to OUT/queue-<job>.log.
# The budget is plateau (docs/results.md, section 5); ETH_QUEUE_BUDGET overrides it (tests: tiny).
# ETH_QUEUE_SET="key=value ..." adds those run-config overrides to every job (each its own runs and
# ledger keys), e.g. ETH_QUEUE_SET="data.mirror=false data.reverse=false" for the table without the
# training augmentations (the shipped config's before 7c81b67).
set -u
if [ $# -lt 3 ]; then
  echo "usage: scripts/eth_queue.sh OUT LEDGER JOB..." >&2
  exit 2
fi
out="$(realpath -m "$1")"; ledger="$(realpath -m "$2")"; shift 2
budget="${ETH_QUEUE_BUDGET:-plateau}"
cd "$(dirname "$0")/.."
py="${PYTHON:-.venv/bin/python}"  # the interpreter with imr installed
[ -x "$py" ] || command -v "$py" > /dev/null || py=python3
mkdir -p "$out"
sets=()
for kv in ${ETH_QUEUE_SET:-}; do sets+=(--set "$kv"); done
for job in "$@"; do
  IFS=: read -r kind scene arg seed <<< "$job"
  case "$kind" in
    eth_ucy) IFS=, read -r -a seeds <<< "$arg"; args=(experiment eth_ucy --seeds "${seeds[@]}" --scenes "$scene") ;;
    abl) args=(experiment eth_ablation --seeds "${seed:-0}" --scenes "$scene" --set loss.regression=mode --variants "$arg") ;;
    *) echo "eth_queue: job $job: kind must be eth_ucy or abl" >&2; exit 2 ;;
  esac
  echo "[eth_queue $(date -u +%H:%M:%S)] $job" >&2
  OMP_NUM_THREADS=1 nice -n 5 "$py" -m imr.cli "${args[@]}" ${sets[@]+"${sets[@]}"} --out "$out" --budget "$budget" \
    --ledger "$ledger" > "$out/queue-${job//[:=,]/_}.log" 2>&1 || echo "eth_queue: $job failed, see its log" >&2
done
