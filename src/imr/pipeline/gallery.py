"""Which validation scenes a gallery of figures shows."""

from __future__ import annotations

import numpy as np


def pick_gallery(truth: list, n: int) -> list[int]:
    """Indices of ``n`` val scenes, multimodal ones first: the focal agent has >= 2 possible routes."""
    def n_routes(scene, routes) -> int:
        if not routes or scene.focal_index < 0:
            return 0
        alt = routes.get(str(scene.agents.track_id[scene.focal_index]))
        return 0 if alt is None else int((np.asarray(alt.probabilities) > 0).sum())

    counts = [n_routes(s, r) for s, r in truth]
    order = sorted(range(len(truth)), key=lambda i: (counts[i] < 2, i))
    return order[:n]
