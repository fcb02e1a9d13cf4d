# ETH/UCY pedestrians, standard leave-one-out protocol: 8 observed / 12 predicted steps at
# 2.5 Hz, best of K = 20, no map. One run per held-out scene; best.ckpt is picked on that
# scene's val/ split only. `imr experiment eth_ucy` (src/imr/experiments/eth.py) runs all five
# and fills in the cache paths; by hand, for zara1:
#
#   imr prep --source eth_ucy --raw ../shared/data/eth_ucy/zara1/train --out data/eth_ucy/zara1/train
#   imr prep --source eth_ucy --raw ../shared/data/eth_ucy/zara1/val --out data/eth_ucy/zara1/val
#   imr train --config configs/eth_ucy.yaml --set data.train_cache=data/eth_ucy/zara1/train \
#       --set data.val_cache=data/eth_ucy/zara1/val --set name=eth_ucy_zara1
name: eth_ucy
data:
  source: eth_ucy
  train_cache: data/eth_ucy/zara1/train
  val_cache: data/eth_ucy/zara1/val
  batch_size: 16
  val_batch_size: 16
  num_workers: 0
  # training augmentations: each window reflected, and played backwards, each with probability
  # 1/2 (docs/results.md section 5, "Reflections"). Val chose both: on univ + zara1 (seeds 0-1)
  # 0.320 m minFDE20 against 0.326 (mirror alone) and 0.330 (none); over all five scenes 0.333
  # against 0.341 without. The previous headline table trained without them: add
  # `--set data.mirror=false --set data.reverse=false` to reproduce or extend it
  mirror: true
  reverse: true
model:
  # the 32-wide model every table of docs/results.md section 5 trains (`imr experiment eth_ucy
  # --budget plateau` runs this file as it is); width 64 was level with it on univ's val
  # (0.306 against 0.303 and 0.312 m minFDE20) at 1.7x the CPU time
  hidden_dim: 32
  num_heads: 4
  head_dim: 8
  num_freq_bands: 16
  dropout: 0.1
  ffn_ratio: 2
  num_agent_layers: 1
  use_map: false
  num_history: 8
  num_future: 12
  num_modes: 20
  num_segments: 3          # 3 segments of 4 steps
  num_iterations: 3
  num_layers_per_block: 1
  a2a_radius: 10.0         # metres: pedestrians interact at a few metres, not 50
  a2m_radius: 10.0
  a2a_neighbors: 16
  a2m_neighbors: 16
  time_span: 8
  decoder_history_span: 8
  anchor: kinematic        # the 20 worlds start from 20 (speed, turn) hypotheses
  anchor_min_step: 0.2     # metres per 0.4 s step: a still pedestrian's anchors read 0.5 m/s along its heading
loss:
  # the per-agent term only (deviation from the paper's mode_world): the benchmark scores each
  # pedestrian's best of 20, and on val mode beat mode_world on both ablation scenes (univ 0.303
  # against 0.341 m minFDE20, zara1 0.346 against 0.348; docs/results.md section 5)
  regression: mode
optim:
  lr: 1.0e-3
  weight_decay: 0.01
  grad_clip_norm: 5.0
trainer:
  max_epochs: 15          # the plateau of the zara1 and univ learning curves (docs/results.md section 5)
  monitor: val/minFDE20
  precision: "32"
