"""How far true futures move when each 20-step block of their per-step displacements is
projected onto the first M polynomials (`imr.model.blocks.polynomial_projection`, what
``model.displacement_basis: M`` does to the heads' outputs): the representation error the
basis would impose on a perfect model (docs/results.md, "Smooth displacements"). Every agent
observed over the whole future (scored agents only with ``--scored``). From the repository root:

    .venv/bin/python scripts/displacement_basis_fit.py ../shared/data/av2/train runs/synth/val --basis 3 4 6 8
"""

from __future__ import annotations

import argparse

import numpy as np

from imr.constants import SCORED_CATEGORIES
from imr.evaluation.evaluate import load_ground_truth
from imr.model.blocks import polynomial_projection

BLOCK = 20
"""Steps per block: the paper config's segment length (60 future steps / 3 segments)."""


def projected_errors(data: str, degree: int, scored: bool) -> np.ndarray:
    """``[n, T_f]`` distance of every agent's projected future from its true future, metres."""
    P = polynomial_projection(BLOCK, degree).double().numpy()
    out = []
    for scene, _ in load_ground_truth(data):
        h = scene.num_history
        agents = np.flatnonzero(np.isin(scene.agents.category, SCORED_CATEGORIES)) if scored else range(
            len(scene.agents.category))
        for i in agents:
            if not scene.agents.valid[i, h - 1:].all():
                continue
            path = scene.agents.position[i, h - 1:]  # [T_f + 1, 2] from the last observed step
            step = np.diff(path, axis=0)  # [T_f, 2]
            if len(step) % BLOCK:
                raise SystemExit(f"{data}: {len(step)} future steps are not blocks of {BLOCK}")
            smooth = (P @ step.reshape(-1, BLOCK, 2)).reshape(-1, 2)
            out.append(np.linalg.norm(path[0] + np.cumsum(smooth, 0) - path[1:], axis=-1))
    return np.stack(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", help="scenario folders, folders of them, or scene caches")
    ap.add_argument("--basis", nargs="+", type=int, default=[3, 4, 6, 8])
    ap.add_argument("--scored", action="store_true", help="scored and focal agents only")
    args = ap.parse_args()
    for data in args.data:
        for degree in args.basis:
            err = projected_errors(data, degree, args.scored)
            ade = err.mean(1)
            print(f"{data}: M = {degree}: {len(err)} agents, mean ADE {ade.mean() * 100:.2f} cm, "
                  f"95th percentile {np.percentile(ade, 95) * 100:.2f} cm, largest point {err.max() * 100:.1f} cm, "
                  f"FDE {err[:, -1].max() * 1e3:.3f} mm at most")


if __name__ == "__main__":
    main()
