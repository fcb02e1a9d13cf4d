# The demo: IMR trained on the synthetic AV2 world (imr synth) on a 2-core CPU in about
# 10 minutes. `imr demo` (make demo) replaces the cache paths with its own; by hand:
#
#   imr synth --out data/synth/train --num 800 --seed 0
#   imr synth --out data/synth/val --num 200 --seed 0 --split-offset 1000000
#   imr prep --source synth --raw data/synth/train --out data/synth/cache/train
#   imr prep --source synth --raw data/synth/val --out data/synth/cache/val
#   imr train --config configs/demo.yaml
#
# Everything not written here is the paper recipe (configs/av2.yaml / the dataclass
# defaults); this file shrinks the model and the schedule to fit the CPU budget, and starts
# the K worlds from anchors (model.anchor, see imr.model.config): in the paper form a
# 5-minute run does not get past constant velocity (docs/results.md). `lane`: road vehicles'
# worlds start on their lane-graph paths (imr.model.lanes), everyone else on the kinematic
# fan; against `kinematic` it took the demo's DAC from 0.898 to 0.992 and its single minFDE6
# from 7.33 to 4.45 m at the same 700 steps (docs/results.md, "The demo").
name: demo
data:
  source: synth
  train_cache: data/synth/cache/train
  val_cache: data/synth/cache/val
  batch_size: 8
  val_batch_size: 16
  num_workers: 0
  pin_memory: false
model:
  hidden_dim: 32
  num_heads: 4
  head_dim: 8
  num_freq_bands: 16
  ffn_ratio: 2
  dropout: 0.0
  num_agent_layers: 1
  num_iterations: 2        # two refinement iterations (the paper config: 6): 0.69x the train step's
                           # CPU time, spent on 900 steps instead of 700 in the same training time;
                           # over two seeds better on 4 of the 6 headline metrics, level on the joint
                           # most likely world, worse on the focal agent's (docs/results.md, "The demo")
  num_layers_per_block: 1
  pl2pl_neighbors: 32
  pl2a_neighbors: 16
  a2a_neighbors: 8
  pl2m_neighbors: 32
  a2m_neighbors: 16
  anchor: lane
  traj_patch: 3            # the paper config's re-encoder tokens (3 steps each): ~1.5x the steps
                           # per second, spent on more steps (docs/results.md, "The demo")
  decoder_history_span: 10 # the decoder reads the last 1 s of history (paper: 3 s), so the agent
                           # encoder computes 10 steps instead of 30: 0.68x the train-step FLOPs,
                           # spent on margin under the 15-minute limit (docs/results.md, "The demo")
optim:
  lr: 2.0e-3
  weight_decay: 0.01
  warmup_steps: 10
  grad_clip_norm: 5.0
trainer:
  accelerator: cpu
  devices: 1
  precision: "32"
  max_epochs: -1
  max_steps: 900           # at 2 iterations, the training CPU time of 700 steps at 3 (736-748 s
                           # against 757-793 s, one thread); `imr demo` on 2 idle cores: 9 min 10 s
                           # (700 steps at 3 iterations: 11 min 33 s; 900 at 3: 15 min 17 s)
  limit_val_batches: 4
  num_sanity_val_steps: 0
  checkpoint_every_n_steps: 100
  log_every_n_steps: 10
