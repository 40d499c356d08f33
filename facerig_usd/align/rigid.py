"""Rigid pre-alignment of a scan to rig space from its locators.

Least-squares rigid (or similarity) Procrustes by the SVD of the cross-covariance (Umeyama, "Least-Squares
Estimation of Transformation Parameters Between Two Point Patterns", IEEE PAMI 1991), made robust to the
markers that the expression moved by trimming: refit on the fraction with the smallest residuals.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["procrustes", "trimmed_procrustes", "apply", "icp_points"]


def procrustes(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
               scale: bool = False) -> np.ndarray:
    """4x4 column-vector transform T minimising sum w |T source - target|^2 (rotation, translation, scale)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    s, t = source - mu_s, target - mu_t
    covariance = (t * w[:, None]).T @ s
    u, sigma, vt = np.linalg.svd(covariance)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.diag([1.0, 1.0, d])
    rotation = u @ fix @ vt
    factor = (sigma * np.diag(fix)).sum() / (w @ (s ** 2).sum(1)) if scale else 1.0
    out = np.eye(4)
    out[:3, :3] = factor * rotation
    out[:3, 3] = mu_t - factor * rotation @ mu_s
    return out


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def trimmed_procrustes(source: np.ndarray, target: np.ndarray, keep: float = 0.5, iterations: int = 6,
                       scale: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Procrustes refit on the ``keep`` fraction of pairs with the smallest residuals; returns the transform
    and the mask of pairs it kept (the rigid sites of this scan)."""
    mask = np.ones(len(source), bool)
    transform = procrustes(source, target, scale=scale)
    for _ in range(iterations):
        residual = np.linalg.norm(apply(transform, source) - target, axis=1)
        mask = residual <= np.quantile(residual, keep)
        transform = procrustes(source[mask], target[mask], scale=scale)
    return transform, mask


def icp_points(source: np.ndarray, target: np.ndarray, initial: np.ndarray | None = None, iterations: int = 30,
               keep: float = 0.6) -> np.ndarray:
    """Rigid ICP of two unlabelled point sets (trimmed, nearest neighbours): the transform taking source to
    target. Used to find labels on a scan whose dots have none yet."""
    transform = np.eye(4) if initial is None else initial.copy()
    tree = cKDTree(target)
    for _ in range(iterations):
        moved = apply(transform, source)
        distance, nearest = tree.query(moved)
        mask = distance <= np.quantile(distance, keep)
        update = procrustes(moved[mask], target[nearest[mask]])
        transform = update @ transform
        if np.abs(update - np.eye(4)).max() < 1e-7:
            break
    return transform
