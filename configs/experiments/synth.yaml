# Base RunConfig of every synthetic-world run of `imr experiment` (src/imr/experiments).
# The budget (src/imr/experiments/budgets.py) sets data, steps, batch, lr and model size on
# top of it; each experiment then sets its switch (loss.regression, model.decoder) and seed.
name: experiment
data:
  source: synth
  shuffle: true
model:
  anchor: kinematic   # as configs/demo.yaml: CPU budgets start the worlds from kinematic anchors
optim:
  weight_decay: 0.1
  scheduler: cosine
  interval: step
  grad_clip_norm: 5.0
trainer:
  monitor: val/avgBrierMinFDE6
  log_every_n_steps: 10
