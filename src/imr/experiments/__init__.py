"""Results experiments, end to end: ``imr experiment NAME --out DIR [--budget] [--seeds]``.

`run_experiment(name, out, budget, seeds)` runs synth data -> prep -> train -> predict -> eval
for one experiment, reusing every finished sub-run in ``DIR/work/<budget>/``
(`imr.experiments.runner`), and writes ``DIR/<name>/results.md``, ``results.json`` and its PNGs.

Experiments (`EXPERIMENTS`): ``loss_ablation``, ``decoder_ablation``, ``ensemble``,
``anchor_ablation`` (`imr.experiments.specs`), ``learning_curve`` (`imr.experiments.curve`), ``eth_ucy``
(`imr.experiments.eth`) and ``eth_ablation`` (`imr.experiments.eth_ablation`). Sizes: `imr.experiments.budgets`.
"""

from imr.experiments.report import EXPERIMENTS, run_experiment

__all__ = ["EXPERIMENTS", "run_experiment"]
