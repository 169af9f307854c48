"""The model's views chosen among the frames SfM registered, by what they cover and how they overlap.

Strategy ``overlap`` (the default where SfM registers): greedy coverage under an overlap constraint.
The first view is the registered frame that sees the most SfM points; each next view is the frame
that adds the most points not yet seen by a chosen view, among those that share at least
``min_share`` of their points with some chosen view (so every view is tied to another by common
structure and the Gaussians of the views meet). Where no frame meets the share, it is halved until one
does. Coverage spreads the views over the trajectory; the share keeps neighbours overlapping, which
index-based sampling cannot know (a fast turn between two photos, a frame that SfM could not place).
The chosen views are returned in input order, each with the reason it was chosen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sfm import SfmResult

__all__ = ["ChosenView", "choose_overlapping"]


@dataclass
class ChosenView:
    """One chosen view.

    Args:
        index: its frame's position in the SfM result
        reason: why it was chosen (for ``report.json``)
        score: the points it added to what the chosen views see
    """

    index: int
    reason: str
    score: float


def choose_overlapping(sfm: SfmResult, n: int, *, min_share: float = 0.3,
                       among: list[int] | None = None) -> list[ChosenView]:
    """Choose ``n`` registered frames that together see the most points while overlapping (module doc).

    Args:
        sfm: the SfM result
        n: views wanted (at most the registered frames)
        min_share: fewest shared points, as a share of the smaller view's points, for a view to count
            as overlapping a chosen one
        among: restrict the choice to these frame positions (default: every registered frame) [M]

    Returns:
        The chosen views in input order [n].
    """
    pool = [i for i in (among if among is not None else range(len(sfm.names))) if sfm.registered[i]]
    if n > len(pool):
        raise ValueError(f"{n} views asked but only {len(pool)} frames are registered")
    seen = [set(sfm.observations[i][0].tolist()) for i in range(len(sfm.names))]
    counts = {i: len(seen[i]) for i in pool}
    first = max(pool, key=lambda i: (counts[i], -i))
    chosen = [ChosenView(first, f"overlap: sees the most SfM points ({counts[first]})", float(counts[first]))]
    covered = set(seen[first])
    share = min_share
    while len(chosen) < n:
        best: tuple[int, int, int, float] | None = None  # (new points, -index, index, share with its neighbour)
        partner = {}
        for j in pool:
            if any(c.index == j for c in chosen):
                continue
            shares = [(len(seen[j] & seen[c.index]) / max(1, min(counts[j], counts[c.index])), c.index) for c in chosen]
            s, k = max(shares)
            if s < share:
                continue
            new = len(seen[j] - covered)
            partner[j] = (k, s)
            if best is None or (new, -j) > (best[0], best[1]):
                best = (new, -j, j, s)
        if best is None:
            share /= 2
            if share < 1e-3:  # no registered frame shares a point with the chosen ones: take the most seen
                rest = [j for j in pool if all(c.index != j for c in chosen)]
                j = max(rest, key=lambda i: (counts[i], -i))
                chosen.append(ChosenView(j, "overlap: shares no point with the views chosen before", 0.0))
                covered |= seen[j]
                share = min_share
            continue
        new, _, j, s = best
        k, _ = partner[j]
        chosen.append(ChosenView(j, f"overlap: adds {new} SfM points, shares {100 * s:.0f}% with "
                                    f"{sfm.names[k]}", float(new)))
        covered |= seen[j]
        share = min_share
    return sorted(chosen, key=lambda c: c.index)


def view_overlaps(sfm: SfmResult, indices: list[int]) -> np.ndarray:
    """Shared-point share of each pair of the given frames [V, V] (1 on the diagonal)."""
    seen = [set(sfm.observations[i][0].tolist()) for i in indices]
    v = len(indices)
    out = np.eye(v)
    for a in range(v):
        for b in range(a + 1, v):
            out[a, b] = out[b, a] = len(seen[a] & seen[b]) / max(1, min(len(seen[a]), len(seen[b])))
    return out
