# The IMR paper recipe on Argoverse 2 (motion forecasting, multi-agent and single-agent).
# This file is the one place the paper's hyperparameters are written out for a run; every
# key mirrors a field of imr.training.run_config.RunConfig (unknown keys are errors).
#
#   imr prep --source av2 --raw <AV2>/train --out data/av2/cache/train --workers 16
#   imr prep --source av2 --raw <AV2>/val   --out data/av2/cache/val   --workers 16
#   imr train --config configs/av2.yaml                       # all visible GPUs, DDP
#   imr train --config configs/av2.yaml --set trainer.devices=8 --set data.batch_size=4
#
# data.batch_size is per device: the paper's batch of 32 scenes is 32 on one GPU
# (activation checkpointing of the encoder keeps it under 80 GB: ~0.6 GB of saved
# activations per scene, measured on CPU, docs/benchmarks.md) or 4 per GPU on 8 GPUs.
name: av2
seed: 0
data:
  source: av2
  train_cache: data/av2/cache/train
  val_cache: data/av2/cache/val
  batch_size: 32
  val_batch_size: 32
  num_workers: 8
  shuffle: true
  pin_memory: true
  mirror: false            # no reflection augmentation: AV2's mirror image drives on the left
  reverse: false           # no time reversal: a car driven backwards against its lane is not a scene
model:
  hidden_dim: 128          # D
  num_heads: 8
  head_dim: 16
  num_freq_bands: 64
  angle_embedding: periodic   # angles embedded through (cos, sin): continuous across +-pi (QCNet: linear)
  dropout: 0.1
  ffn_ratio: 4
  num_history: 50          # T_h, 5 s at 10 Hz
  num_future: 60           # T_f, 6 s at 10 Hz
  num_modes: 6             # K worlds
  use_map: true
  num_map_layers: 1
  num_agent_layers: 2
  pl2pl_radius: 150.0
  pl2a_radius: 50.0
  a2a_radius: 50.0
  time_span: 10
  pl2pl_neighbors: 160
  pl2a_neighbors: 80
  a2a_neighbors: 32
  decoder: iterative
  num_iterations: 6        # N
  num_segments: 3          # S (20 steps each)
  num_layers_per_block: 3  # L
  decoder_history_span: 30
  pl2m_radius: 150.0
  a2m_radius: 150.0
  pl2m_neighbors: 160
  a2m_neighbors: 64
  traj_patch: 3            # re-encoder tokens of 3 steps: a speed deviation (imr.model.config)
  min_scale: 0.1
  anchor: none             # the paper's output form: agent-frame positions, no anchors
  anchor_query: false      # no anchors, so nothing to encode (lane anchors: imr.model.config)
  world_frames: agent      # the paper's; fan turns the worlds apart (a CPU-budget deviation: imr.model.config)
  refine: absolute         # the paper's: every iteration re-decodes whole positions (offset: QCNet's refinement)
  step_unit: metre         # the paper's: heads emit metres (speed: units of the agent's last step)
  displacement_basis: 0    # the paper's: a free displacement per step (6: each segment on 6 polynomials, imr.model.config)
  activation_checkpointing: except_decoder_blocks  # batch 32 on one 80 GB GPU; keeping the
                                                  # decoder's activations: ~1/4 less step time
loss:
  regression: mode_world
  w_mode: 0.5
  w_world: 1.0
  w_cls_world: 1.0
  w_cls_mode: 1.0
  focal_gamma: 2.0
  iteration_weights: null
  world_warmup_steps: 0     # the paper's: the world term at full weight from the first step
  world_from_iteration: 0   # the paper's: the world term trains every decoder iteration
optim:
  lr: 5.0e-4
  weight_decay: 0.1
  betas: [0.9, 0.999]
  eps: 1.0e-8
  scheduler: cosine
  interval: step
  eta_min: 0.0
  warmup_steps: 0
  grad_clip_norm: null
trainer:
  max_epochs: 60
  max_steps: -1
  accelerator: auto
  devices: auto
  num_nodes: 1
  strategy: auto           # DDP whenever more than one device is used
  precision: auto          # bf16-mixed on GPUs that support it
  deterministic: false
  accumulate_grad_batches: 1
  log_every_n_steps: 50
  val_check_interval: 1.0
  check_val_every_n_epoch: 1
  limit_train_batches: 1.0
  limit_val_batches: 1.0
  num_sanity_val_steps: 2
  checkpoint_every_n_steps: 1000
  keep_epoch_checkpoints: true   # checkpoints/epoch=N.ckpt for each of the 60 epochs
  monitor: val/avgBrierMinFDE6
  enable_progress_bar: true
nonfinite_loss: error
run_root: runs
