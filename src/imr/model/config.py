"""`ModelConfig`: every size and switch of the IMR model, in one frozen dataclass.

Decision: the defaults ARE the paper / QCNet-AV2 values (D = 128, 8 heads x 16, 64 Fourier
bands, dropout 0.1, K = 6 worlds, N = 6 iterations, S = 3 segments, L = 3 layers, encoder
radii 50 / 150 m, temporal span 10, decoder history span 30). They live here once;
``configs/av2.yaml`` mirrors them and small configs (demo, tests) override fields.

The neighbour-set sizes ``*_neighbors`` (``E`` per relation) keep the E nearest senders inside
the radius, sized above the in-radius counts of the real AV2 samples (``imr bench
neighbors``; the counts and how the values were chosen are in docs/benchmarks.md,
"Neighbour sets"). Padding costs memory traffic only (relation embeddings and projections run
on valid pairs).
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Literal

from imr.constants import AV2_MAX_WORLDS, AV2_NUM_FUTURE, AV2_NUM_HISTORY, NUM_KINEMATIC_ANCHORS


@dataclass(frozen=True)
class Recompute:
    """What backward does with one kind of region (`imr.model.layers.maybe_checkpoint`): keep its
    activations (``on`` False), or recompute its forward, keeping the outputs that
    `ModelConfig.recompute_keep_inner` names. True exactly when the region is recomputed."""

    on: bool
    keep_inner: int = 0

    def __bool__(self) -> bool:
        return self.on


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of `imr.model.IMR`."""

    # --- widths -----------------------------------------------------------------------------
    hidden_dim: int = 128
    """D: width of every token."""
    num_heads: int = 8
    """Attention heads."""
    head_dim: int = 16
    """Width of one head (num_heads * head_dim need not equal hidden_dim)."""
    num_freq_bands: int = 64
    """Learned Fourier frequencies per continuous relative feature (of an angle: half on its
    cosine, half on its sine)."""
    angle_embedding: Literal["periodic", "linear"] = "periodic"
    """How angle features (azimuths, relative headings, motion angles) are embedded.
    ``periodic``: QCNet's learned-frequency embedding of the angle's unit vector (cos a, sin a),
    continuous across +-pi, so the model is rotation invariant even where an input angle is
    exactly +-pi (a deviation from QCNet, `imr.model.layers.FourierEmbedding`). ``linear``:
    QCNet's embedding of the raw wrapped angle, which jumps by 2 pi there."""
    dropout: float = 0.1
    """Dropout on attention weights, attention outputs and FFN hidden units."""
    ffn_ratio: int = 4
    """FFN hidden width = ffn_ratio * hidden_dim."""

    # --- horizon and outputs ----------------------------------------------------------------
    num_history: int = AV2_NUM_HISTORY
    """T_h: observed steps the model expects (AV2 50, ETH/UCY 8)."""
    num_future: int = AV2_NUM_FUTURE
    """T_f: predicted steps (AV2 60, ETH/UCY 12); must be divisible by num_segments."""
    num_modes: int = AV2_MAX_WORLDS
    """K: worlds (joint futures) per scene."""

    # --- encoder ----------------------------------------------------------------------------
    use_map: bool = True
    """Build the map encoder and the map attentions (False for ETH/UCY, which has no map)."""
    num_map_layers: int = 1
    """Polygon -> polygon layers after the points -> polygon layer."""
    num_agent_layers: int = 2
    """Agent encoder layers, each [temporal, map -> agent, social]."""
    pl2pl_radius: float = 150.0
    """Metres; polygons a polygon attends to."""
    pl2a_radius: float = 50.0
    """Metres; polygons an agent-timestep token attends to."""
    a2a_radius: float = 50.0
    """Metres; other agents at the same step an agent-timestep token attends to."""
    time_span: int = 10
    """Previous steps of its own track an agent-timestep token attends to."""
    pl2pl_neighbors: int = 160
    """E for polygon -> polygon. (Points -> polygon uses every point vector of the polygon,
    E = V; temporal uses E = time_span; history -> world query E = decoder_history_span.)"""
    pl2a_neighbors: int = 80
    """E for polygon -> agent-timestep."""
    a2a_neighbors: int = 32
    """E for agent -> agent at the same step."""

    # --- decoder ----------------------------------------------------------------------------
    decoder: Literal["iterative", "propose_refine"] = "iterative"
    """IMR's iterative segmented decoder, or the QCNet-style propose-and-refine baseline."""
    num_iterations: int = 6
    """N: decoder iterations (each outputs a whole trajectory)."""
    num_segments: int = 3
    """S: segments per iteration (T_f / S steps each)."""
    num_layers_per_block: int = 3
    """L: interaction layers per block (then one attention across worlds)."""
    decoder_history_span: int = 30
    """Last history tokens of its own track a world query attends to."""
    pl2m_radius: float = 150.0
    """Metres; polygons a world query attends to (around the agent at T_h - 1)."""
    a2m_radius: float = 150.0
    """Metres; other agents of the same world a query attends to."""
    pl2m_neighbors: int = 160
    """E for polygon -> world query."""
    a2m_neighbors: int = 64
    """E for agent -> agent within a world."""
    traj_patch: int = 1
    """Future steps per token of the trajectory re-encoder (temporal self-attention + LSTM
    over T_f / traj_patch tokens, each token embedding its steps' positions together). 1 = one
    token per step (the paper's form); a patch of p steps divides the re-encoder's work by
    about p while every position still enters. Must divide num_future. configs/av2.yaml uses
    3 (20 tokens of 0.3 s), a speed deviation whose cost and accuracy are in
    docs/benchmarks.md and docs/results.md (decoder ablation)."""
    min_scale: float = 0.1
    """Floor of the Laplace scale, metres: b_t = sum of the head's per-step increments
    (elu(.) + 1 each) up to t, + min_scale (`imr.model.blocks.accumulate`)."""
    anchor: Literal["none", "kinematic", "lane"] = "none"
    """What the position heads are relative to. ``none`` (the paper): they emit agent-frame
    positions. ``kinematic``: world ``k`` is relative to
    the ``k``-th fixed (speed scale, turn) hypothesis of `imr.model.anchors` (the first is
    constant velocity), so an untrained model already predicts K distinct worlds. A deviation
    for short CPU budgets: in the paper form the K worlds start identical and the first
    thousands of steps go to learning speed and breaking that symmetry (docs/results.md);
    the scales and logits are unchanged. ``lane``: the kinematic anchors, with each road
    vehicle's first worlds replaced by its lane-graph paths under a few speed profiles
    (`imr.model.lanes`; AV2-format maps at 10 Hz): a map prior the paper does not use, whose
    hand-set form alone (`imr predict --baseline lane`) beats the trained kinematic form on the
    focal agent's best of 6 (docs/results.md). Paper recipe: none."""
    anchor_min_step: float = 0.0
    """Metres per observed step below which an anchor reads ``anchor_min_step`` along the
    agent's heading instead of its last step (`imr.model.anchors.anchor_step_local`), so the K
    anchors of a pedestrian standing still at ``T_h - 1`` do not all collapse onto its current
    position. 0 = off (the last step as it is; AV2 and the synthetic world keep it).
    configs/eth_ucy.yaml: 0.2 m per 0.4 s step (0.5 m/s)."""
    anchor_hypotheses: tuple[tuple[float, float], ...] = ()
    """The (speed scale, turn over the horizon in radians) of each world's kinematic anchor, in
    world order (a negative speed scale runs the arc backwards; ``(0, 0)`` leaves the world
    free, its heads emitting whole positions); empty = the hand-set
    `imr.model.anchors.HYPOTHESES` (made for AV2's vehicles: turns up to 1.5 rad).
    `imr.training.anchor_fit.fit_hypotheses` fits a set to a training split (``imr experiment
    eth_ablation`` variants ``anchor=fitted``, per held-out scene on its training windows, and
    ``anchor=mixed``). Only with ``anchor`` kinematic or lane."""
    world_frames: Literal["agent", "fan"] = "agent"
    """The frame each world's positions are decoded in, with ``anchor: none``. ``agent`` (the
    paper): every world in the agent frame. ``fan``: world ``k`` in the agent frame turned by
    `imr.model.anchors.world_turns` (the chord direction of the ``k``-th anchor hypothesis: 0
    for the straight ones, +-0.75 rad for the turning ones), so the untrained worlds already
    point apart across the road. A deviation that breaks the paper form's symmetric collapse:
    with shared heads the K worlds start straight, left and right turns are won by the same
    worlds, and they stay straight (docs/results.md, "Why the paper form covers fewer
    routes"). An exact reparametrisation (any trajectory is still reachable); the scales and
    logits are unchanged. Paper recipe: agent."""
    refine: Literal["absolute", "offset"] = "absolute"
    """What the iterative decoder's iterations after the first decode. ``absolute`` (the paper):
    every iteration re-decodes whole positions from ``base`` (origin or anchor), so a later
    iteration has to rebuild the trajectory from its features. ``offset`` (QCNet's refinement
    stage, applied to every later iteration): iteration ``i > 0`` adds its summed displacements
    to the previous iteration's trajectory, detached; its heads start at zero, so an untrained
    iteration repeats the one before. At the medium budget the absolute form's
    later iterations were no better than the first (docs/results.md). Iterative
    decoder only (propose_refine refines offsets by construction). Measured: with the fan and
    the mode loss it takes the paper form's focal minFDE6 at the medium budget from 6.80 to
    4.79 m, level with the kinematic anchors (docs/results.md). Paper recipe: absolute."""
    anchor_query: bool = False
    """With an anchor, add the re-encoder's embedding of each world's anchor trajectory
    (`imr.model.blocks.TrajectoryEncoder`, shared with the later iterations) to the first
    iteration's queries, so a world's query knows where its anchor goes. With ``anchor: lane``
    world ``k`` is a different path for each agent (its ``k``-th lane-graph path and profile),
    which the learned world embedding alone cannot say; the kinematic anchors are the same
    hypothesis for every agent, so their world embedding already does. Unused with
    ``anchor: none``. Measured on the demo with lane anchors (one seed): better on the most
    likely world and the joint metrics, level on the focal best of 6, a little worse on coverage
    and DAC (docs/results.md, "The demo"); so the demo keeps it off. Paper recipe: false."""
    step_unit: Literal["metre", "speed"] = "metre"
    """What one unit of the position heads' output is. ``metre`` (the paper): displacements and
    scale increments in metres. ``speed``: in units of the agent's own last observed step
    (`imr.model.anchors.last_step_local`, metres per step), never below ``step_unit_floor``,
    so a head that emits ``(1, 0)`` every step predicts constant velocity for every agent at
    any speed, the scale grows with the speed, and the heads need not learn each agent's speed
    from the encoder's features. A deviation for the paper form (anchor none), where the K
    worlds must otherwise learn speed before they can be told apart (docs/results.md, "Turned
    world frames"): the remaining gap to the kinematic anchors, which scale every world by the
    last step. A fixed per-agent rescaling: any trajectory is reachable, no new parameters,
    rotation invariant. Measured at the medium budget with the fan: faster at first, no better
    by step 1200-2100, with the paper's loss or with the mode loss and offset refinement
    (docs/results.md, "Offset refinement, speed units"). Paper recipe: metre."""
    step_unit_floor: float = 0.2
    """With ``step_unit: speed``, the smallest unit in metres per step (0.2 m per 0.1 s = 2 m/s
    at AV2's 10 Hz), so an agent standing still at ``T_h - 1`` can still be predicted to drive
    off. Unused with ``metre``."""
    displacement_basis: int = 0
    """Project every block of ``segment_length`` steps (20 at the paper config) of a head's
    per-step displacements onto the first ``displacement_basis`` polynomials of the step index
    (`imr.model.blocks.polynomial_projection`; 0, or at least ``segment_length``: off, one free
    output per step, the paper's head). A fixed linear map after the heads' last layer: no new
    parameters, every block's summed displacement (so the segment's end point) is kept exactly,
    and it can be switched on for a model trained without it. Why: the paper form emits each
    step's displacement on its own, and at the medium budget its worlds wiggle (a mean change
    of direction of 21.7 degrees a step against the routes' 0.6); projected onto 6 polynomials
    the same predictions keep every FDE and turn 3.2 degrees a step, while the true futures of
    the shared AV2 scenarios move by 5 mm on average under the same projection. Trained with
    it (medium budget, one seed) the worlds are smooth from the start but no more accurate, so
    the measured use is at inference on a per-step model (docs/results.md, "Smooth
    displacements"). Paper recipe: 0."""
    # --- memory -----------------------------------------------------------------------------
    activation_checkpointing: Literal["none", "except_decoder_blocks", "all"] = "none"
    """What backward recomputes (torch.utils.checkpoint) instead of keeping: ``none``;
    ``except_decoder_blocks``: the encoder layers, the relation embeddings and the trajectory
    re-encoder; ``all``: those and the decoder's interaction blocks, which hold about a third
    of a train step's saved activations but are most of what would be recomputed
    (docs/benchmarks.md, "Activation checkpointing")."""
    recompute_keep_inner: int = 0
    """Selective recomputation: in every recomputed region, keep from the forward the outputs of
    the LSTM and of the matrix products whose inner dimension is at least this, so backward
    replays only the rest of the region (0: keep nothing, plain checkpointing). A product
    ``[M, k] @ [k, n]`` costs ``2 M k n`` FLOPs for ``4 M n`` bytes kept, so ``k / 2`` FLOPs per
    byte: a larger value keeps fewer, better-paying outputs. The gradients are bit-identical
    either way (a kept output is the forward's own). No effect without activation_checkpointing
    or under autocast (`imr.model.layers.maybe_checkpoint` says why); a value above every inner
    dimension keeps the LSTM's outputs only. Timings and memory: docs/benchmarks.md
    ("Selective recomputation")."""

    def __post_init__(self) -> None:
        if self.num_future % self.num_segments:
            raise ValueError(
                f"ModelConfig: num_future={self.num_future} is not divisible by "
                f"num_segments={self.num_segments}; pick segments that split the horizon"
            )
        if self.recompute_keep_inner < 0:
            raise ValueError(f"ModelConfig: recompute_keep_inner must be >= 0 (0 = keep nothing), "
                             f"got {self.recompute_keep_inner}")
        if self.traj_patch < 1 or self.num_future % self.traj_patch:
            raise ValueError(
                f"ModelConfig: traj_patch={self.traj_patch} must be >= 1 and divide "
                f"num_future={self.num_future}"
            )
        if self.anchor_hypotheses:
            if self.anchor == "none":
                raise ValueError("ModelConfig: anchor_hypotheses are the kinematic anchors' (speed, turn) pairs; "
                                 "with anchor 'none' there are none: use anchor kinematic or leave them empty")
            if len(self.anchor_hypotheses) < self.num_modes:
                raise ValueError(f"ModelConfig: {len(self.anchor_hypotheses)} anchor_hypotheses for "
                                 f"num_modes={self.num_modes}: give one (speed scale, turn) pair per world")
            for i, h in enumerate(self.anchor_hypotheses):
                if len(h) != 2 or not (math.isfinite(h[0]) and math.isfinite(h[1])):
                    raise ValueError(f"ModelConfig: anchor_hypotheses[{i}] = {list(h)} must be a finite "
                                     "[speed scale, turn in radians] pair")
        elif self.anchor != "none" and self.num_modes > NUM_KINEMATIC_ANCHORS:
            raise ValueError(f"ModelConfig: anchor {self.anchor!r} has {NUM_KINEMATIC_ANCHORS} hypotheses (imr.model.anchors); "
                             f"num_modes={self.num_modes}: use anchor none")
        if self.world_frames == "fan" and self.anchor != "none":
            raise ValueError("ModelConfig: world_frames 'fan' turns the paper form's worlds apart; with "
                             f"anchor {self.anchor!r} the anchors already do: use world_frames agent")
        if self.world_frames == "fan" and self.num_modes > NUM_KINEMATIC_ANCHORS:
            raise ValueError(f"ModelConfig: world_frames 'fan' has {NUM_KINEMATIC_ANCHORS} directions "
                             f"(imr.model.anchors); num_modes={self.num_modes}: use world_frames agent")
        if self.refine == "offset" and self.decoder != "iterative":
            raise ValueError(f"ModelConfig: refine 'offset' is for the iterative decoder; {self.decoder!r} "
                             "refines offsets by construction: use refine absolute")
        if self.step_unit == "speed" and not self.step_unit_floor > 0:
            raise ValueError(f"ModelConfig: step_unit 'speed' needs step_unit_floor > 0 metres per step, "
                             f"got {self.step_unit_floor}")
        if self.displacement_basis < 0:
            raise ValueError(f"ModelConfig: displacement_basis must be >= 0 polynomials (0 = off), got {self.displacement_basis}")
        if not self.anchor_min_step >= 0:
            raise ValueError(f"ModelConfig: anchor_min_step must be >= 0 metres per step, got {self.anchor_min_step}")
        for name in ("hidden_dim", "num_heads", "head_dim", "num_modes", "num_iterations",
                     "num_segments", "num_layers_per_block", "num_history", "num_future"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig: {name} must be >= 1, got {getattr(self, name)}")

    @property
    def recompute(self) -> Recompute:
        """Whether (and how) the encoder, the relation embeddings and the re-encoder are recomputed."""
        return Recompute(self.activation_checkpointing != "none", self.recompute_keep_inner)

    @property
    def recompute_decoder_blocks(self) -> Recompute:
        """Whether (and how) the decoder's interaction blocks are recomputed too."""
        return Recompute(self.activation_checkpointing == "all", self.recompute_keep_inner)

    @property
    def segment_length(self) -> int:
        """Future steps per segment (T_f / S)."""
        return self.num_future // self.num_segments
