"""Smooth face regions from the rig's marker sites, for a rig that has none painted (the talk's 8 regions).

Marker sites are clustered by k-means (Lloyd's algorithm, farthest-point initialisation, so it is
deterministic) and every vertex gets a softmax of its squared distance to the cluster centres: a partition of
unity that falls off smoothly across region borders, as an artist would paint it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["make_regions", "DEFAULT_REGION_COUNT"]

DEFAULT_REGION_COUNT = 8


def make_regions(points: np.ndarray, site_points: np.ndarray, count: int = DEFAULT_REGION_COUNT,
                 softness: float = 0.35, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(V, count) vertex weights summing to one, and the (M,) region of every marker site."""
    if len(site_points) < count:
        raise ValueError(f"{len(site_points)} marker sites cannot make {count} regions")
    centres = [site_points[np.argmax(site_points[:, 1])]]
    for _ in range(count - 1):
        gap = np.min(np.linalg.norm(site_points[:, None] - np.asarray(centres)[None], axis=2), axis=1)
        centres.append(site_points[np.argmax(gap)])
    centres = np.asarray(centres, dtype=np.float64)
    for _ in range(iterations):
        assign = np.argmin(np.linalg.norm(site_points[:, None] - centres[None], axis=2), axis=1)
        moved = np.array([site_points[assign == k].mean(0) if (assign == k).any() else centres[k]
                          for k in range(count)])
        if np.allclose(moved, centres):
            break
        centres = moved
    spread = np.median(np.min(np.linalg.norm(centres[:, None] - centres[None] + np.eye(count)[..., None] * 1e9,
                                             axis=2), axis=1))
    d2 = ((points[:, None, :] - centres[None]) ** 2).sum(-1)
    logits = -d2 / (2.0 * (softness * spread) ** 2)
    logits -= logits.max(1, keepdims=True)
    weights = np.exp(logits)
    weights /= weights.sum(1, keepdims=True)
    return weights, assign
