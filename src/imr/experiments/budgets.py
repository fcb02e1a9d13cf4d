"""`Budget`: how much data, training and model one experiment run gets, in one place.

Frozen budgets (`BUDGETS`); every experiment reads its sizes from the one it is given, so
a table is always "this budget", never a mix:

- ``tiny``: the CI check (tests/test_experiments.py): a handful of scenes, 2 training steps of
  `TINY_MODEL`, one seed (two for the ensemble), two loss variants in ``eth_ablation``.
  Numbers are meaningless; it proves the pipeline runs end to end.
- ``small``: sized for a shared 2-core CPU (`SMALL_MODEL`, the demo's 32-wide model with N = 3
  decoder iterations, reduced neighbour sets, 120 steps of 8 scenes on 800 synthetic scenes).
  Far from the paper's recipe: compare rows with each other, not with the paper.
- ``full``: sized for a free multi-core CPU or any GPU (`FULL_MODEL`, 64-wide, N = 6, 600 steps
  of 8 scenes on 2000 scenes).
- ``converged``: the ETH/UCY training plan (synthetic sizes as ``full``): every
  scene trained for ``CONVERGED_EPOCHS`` epochs of the peers' training windows, validated on
  the whole val/ split every epoch (the learning curve, and best.ckpt selected on it), three
  seeds, a bootstrap interval over test pedestrians. Hours of CPU: run it scene by scene
  (``--scenes``); every finished run is reused by the next invocation.
- ``plateau``: ``converged`` cut to ``PLATEAU_EPOCHS``, where the learning curves of two
  scenes flattened on val: the per-scene, three-seed tables and the ablations at half the CPU.

Every run trains on one torch thread by default (``Budget.threads``), against thread
oversubscription on a machine whose cores are busy; the run lengths and thread timings behind
these choices are in docs/benchmarks.md ("Measurements behind defaults").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from imr.training.model_size import FULL_MODEL, SMALL_MODEL, TINY_MODEL, model_overrides

CURVE_FORMS = ("paper", "kinematic", "fan", "refine", "lane", "smooth")
"""The forms ``learning_curve`` can train (the keys of `imr.experiments.curve.FORMS`)."""
ETH_VARIANTS = ("loss=mode_world", "loss=mode", "loss=world", "anchor=kinematic", "anchor=kinematic_nofloor",
                "anchor=none", "anchor=fitted", "anchor=mixed", "width=32", "width=64", "width=128",
                "augment=none", "augment=mirror", "augment=reverse", "augment=mirror_reverse")
"""The variants ``eth_ablation`` can train, ``<ablation>=<value>`` (the keys of
`imr.experiments.eth_ablation.VARIANTS`)."""


@dataclass(frozen=True)
class Budget:
    """Sizes of one experiment run (synthetic AV2 world and ETH/UCY)."""

    name: str
    # --- synthetic AV2 world --------------------------------------------------------------
    num_train: int
    """synthetic training scenarios (dataset seed 0, indices 0..num_train-1)"""
    num_val: int
    """synthetic validation scenarios (disjoint indices); every table is scored on them"""
    max_steps: int
    """optimiser steps per training run"""
    batch_size: int
    """scenes per training batch"""
    model: tuple[str, ...]
    """``model.*`` overrides: width, heads, iterations, neighbour-set sizes"""
    lr: float
    """peak AdamW learning rate (cosine to 0 over max_steps)"""
    seeds: tuple[int, ...]
    """training seeds of the ablations (mean and std are over these)"""
    ensemble_seeds: tuple[int, ...]
    """training seeds of the ensemble members"""
    val_batches: int
    """validation batches Lightning runs per check (logging only on synth; last.ckpt is scored)"""
    num_figure_scenes: int
    """val scenes drawn side by side in the loss figure"""
    latency_repeats: int
    """timed passes over the latency batches (the median is reported)"""
    latency_batches: int
    """val batches (of predict_batch_size scenes) timed per number of iterations"""
    # --- ETH/UCY --------------------------------------------------------------------------
    eth_scenes: tuple[str, ...]
    """leave-one-out scenes trained and tested"""
    eth_max_rows: int | None
    """rows kept from the start of every ETH/UCY file (None = all; tiny keeps a few windows)"""
    eth_max_steps: int
    """optimiser steps per ETH/UCY run"""
    eth_batch_size: int
    """windows per ETH/UCY training batch"""
    eth_val_every: int
    """validate (and update best.ckpt, selected on val/) every this many training batches"""
    eth_model: tuple[str, ...]
    """``model.*`` overrides of the ETH/UCY runs (empty: ``configs/eth_ucy.yaml``'s model as shipped)"""
    eth_epochs: int | None = None
    """if set, each ETH/UCY run trains this many epochs of its training windows (replaces
    ``eth_max_steps``, which then only names the budget)"""
    eth_seeds: tuple[int, ...] = (0,)
    """training seeds per ETH/UCY scene (``--seeds`` replaces them); tables give mean ± std"""
    eth_val_batches: int | None = None
    """val batches per validation (of ``predict_batch_size`` windows; None = the whole val/ split)"""
    eth_protocol: str = "peers"
    """test set of the main table (`imr.data.eth_ucy.PROTOCOLS`; both are always scored)"""
    eth_bootstrap: int = 1000
    """resamples of the test pedestrians for the 95 % interval (0 = none)"""
    eth_overrides: tuple[str, ...] = ()
    """eth_ucy: run-config overrides ``KEY=VALUE`` of an ablation variant (``--set``), applied
    after the budget's own, so part of every run's key; its tables go to ``OUT/eth_ucy-<variant>``"""
    curve_every: int = 0
    """learning_curve: keep and score a checkpoint every this many steps (0 = max_steps / 4)"""
    curve_forms: tuple[str, ...] = CURVE_FORMS
    """learning_curve: the forms trained and scored (`CURVE_FORMS`; ``--forms``)"""
    eth_variants: tuple[str, ...] = ETH_VARIANTS
    """eth_ablation: the variants trained and compared (`ETH_VARIANTS`; ``--variants``)"""
    # --- machine --------------------------------------------------------------------------
    threads: int = 1
    """torch intra-op threads while the experiment runs"""
    workers: int = 2
    """worker processes of synth and prep"""
    predict_batch_size: int = 8
    """scenes per batch when predicting"""

    def __post_init__(self) -> None:
        if min(self.num_train, self.num_val, self.max_steps, self.batch_size, self.eth_max_steps) < 1:
            raise ValueError(f"budget {self.name}: sizes and steps must be >= 1")
        if not self.seeds or len(self.ensemble_seeds) < 2 or not self.eth_seeds:
            raise ValueError(f"budget {self.name}: needs >= 1 seed, >= 1 ETH/UCY seed and >= 2 ensemble seeds")
        if not self.curve_forms or not set(self.curve_forms) <= set(CURVE_FORMS):
            raise ValueError(f"budget {self.name}: curve_forms must be among {CURVE_FORMS}, got {self.curve_forms}")
        if not self.eth_variants or not set(self.eth_variants) <= set(ETH_VARIANTS):
            raise ValueError(f"budget {self.name}: eth_variants must be among {ETH_VARIANTS}, got {self.eth_variants}")
        if self.eth_protocol not in ("peers", "sgan"):  # imr.data.eth_ucy.PROTOCOLS, not imported here
            raise ValueError(f"budget {self.name}: eth_protocol must be 'peers' or 'sgan', got {self.eth_protocol!r}")


SMALL_NEIGHBOURS = model_overrides(pl2pl_neighbors=32, pl2a_neighbors=16, a2a_neighbors=8, pl2m_neighbors=32,
                                   a2m_neighbors=16)

TINY = Budget(
    name="tiny", num_train=8, num_val=4, max_steps=2, batch_size=2,
    model=TINY_MODEL.overrides() + SMALL_NEIGHBOURS, lr=1e-3,
    seeds=(0,), ensemble_seeds=(0, 1), val_batches=1, num_figure_scenes=1, latency_repeats=1, latency_batches=1,
    eth_scenes=("zara1",), eth_max_rows=400, eth_max_steps=2, eth_batch_size=2, eth_val_every=1,
    eth_model=TINY_MODEL.overrides(), predict_batch_size=4, eth_val_batches=2, eth_bootstrap=50,
    eth_variants=("loss=mode_world", "loss=mode"),
)
SMALL = Budget(
    name="small", num_train=800, num_val=200, max_steps=120, batch_size=8,
    model=SMALL_MODEL.overrides() + SMALL_NEIGHBOURS, lr=2e-3,
    seeds=(0, 1, 2), ensemble_seeds=(0, 1, 2, 3, 4), val_batches=2, num_figure_scenes=3,
    latency_repeats=3, latency_batches=4,
    eth_scenes=("eth", "hotel", "univ", "zara1", "zara2"), eth_max_rows=None, eth_max_steps=300,
    eth_batch_size=8, eth_val_every=100, eth_model=SMALL_MODEL.overrides(), eth_val_batches=20,
)
FULL = Budget(
    name="full", num_train=2000, num_val=400, max_steps=600, batch_size=8,
    model=FULL_MODEL.overrides(), lr=5e-4,
    seeds=(0, 1, 2), ensemble_seeds=(0, 1, 2, 3, 4), val_batches=10, num_figure_scenes=4,
    latency_repeats=5, latency_batches=8,
    eth_scenes=("eth", "hotel", "univ", "zara1", "zara2"), eth_max_rows=None, eth_max_steps=2000,
    eth_batch_size=16, eth_val_every=250, eth_model=FULL_MODEL.overrides(), eth_val_batches=100,
)
# ETH/UCY converged plan: an epoch is ~150-200 batches of 16 training windows per scene;
# ``eth_val_every`` larger than an epoch is capped to one epoch by the runner (one val per epoch).
CONVERGED_EPOCHS = 30
CONVERGED = Budget(
    name="converged", num_train=2000, num_val=400, max_steps=600, batch_size=8,
    model=FULL_MODEL.overrides(), lr=1e-3,
    seeds=(0, 1, 2), ensemble_seeds=(0, 1, 2, 3, 4), val_batches=10, num_figure_scenes=4,
    latency_repeats=5, latency_batches=8,
    eth_scenes=("eth", "hotel", "univ", "zara1", "zara2"), eth_max_rows=None,
    eth_max_steps=CONVERGED_EPOCHS * 200, eth_epochs=CONVERGED_EPOCHS, eth_batch_size=16,
    eth_val_every=10**9, eth_model=(),  # configs/eth_ucy.yaml's own model, the one its tables report
    eth_seeds=(0, 1, 2), eth_val_batches=None, predict_batch_size=16,
)
# The ETH/UCY plateau plan: the converged plan cut to the epoch where both learning curves
# (zara1, univ at CONVERGED_EPOCHS) stopped improving on val (docs/results.md §5). A new budget
# rather than a smaller CONVERGED_EPOCHS, so the curve runs keep their keys and stay reusable.
PLATEAU_EPOCHS = 15
PLATEAU = dataclasses.replace(
    CONVERGED, name="plateau", eth_max_steps=PLATEAU_EPOCHS * 200, eth_epochs=PLATEAU_EPOCHS,
)
# The learning curve's budget: >= 4000 training scenes and about an hour of training per run
# on one core of the 2-core machine (two runs side by side), the demo's model (configs/demo.yaml:
# 32 wide, no dropout, 3-step trajectory tokens; ~0.9 s a step of 8 scenes on one idle thread).
MEDIUM = dataclasses.replace(
    SMALL, name="medium", num_train=4000, max_steps=3600, seeds=(0,), curve_every=300,
    val_batches=1, model=SMALL.model + model_overrides(dropout=0.0, traj_patch=3),
)
BUDGETS: dict[str, Budget] = {b.name: b for b in (TINY, SMALL, MEDIUM, FULL, CONVERGED, PLATEAU)}


def get_budget(name: str) -> Budget:
    """The budget called ``name``; ValueError listing the choices otherwise."""
    try:
        return BUDGETS[name]
    except KeyError:
        raise ValueError(f"unknown budget {name!r}; choose one of {sorted(BUDGETS)}") from None
