"""Rigid pre-alignment of a scan to rig space: a global search over orientations (:func:`coarse_pose`, a
scanner's frame is its own), then from its locators.

Least-squares rigid (or similarity) Procrustes by the SVD of the cross-covariance (Umeyama, "Least-Squares
Estimation of Transformation Parameters Between Two Point Patterns", IEEE PAMI 1991), made robust to the
markers that the expression moved by trimming: refit on the fraction with the smallest residuals.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["procrustes", "trimmed_procrustes", "apply", "icp_points", "coarse_pose", "proper_axis_maps",
           "point_to_plane_step", "surface_pose"]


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


def proper_axis_maps() -> np.ndarray:
    """The 24 rotations that map the coordinate axes onto the coordinate axes (signed permutations, det +1)."""
    import itertools

    out = []
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), order] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.asarray(out)


def _principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centre = points.mean(0)
    _, vectors = np.linalg.eigh(np.cov((points - centre).T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] *= -1
    return centre, vectors


def _rodrigues(omega: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(omega))
    if angle < 1e-12:
        return np.eye(3)
    k = omega / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def point_to_plane_step(moved: np.ndarray, target: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The rigid update (4x4) minimising sum ((R p + t - q) . n)^2 for pairs (p, q) with target normals n,
    linearised in the rotation (Chen and Medioni, "Object Modelling by Registration of Multiple Range Images",
    1992; the linear form of Low, "Linear Least-Squares Optimization for Point-to-Plane ICP", 2004)."""
    rows = np.concatenate([np.cross(moved, normals), normals], axis=1)      # (N, 6): [p x n, n]
    rhs = -((moved - target) * normals).sum(1)
    solution, *_ = np.linalg.lstsq(rows, rhs, rcond=None)
    update = np.eye(4)
    update[:3, :3] = _rodrigues(solution[:3])
    update[:3, 3] = solution[3:]
    return update


def coarse_pose(scan: np.ndarray, rig: np.ndarray, rig_normals: np.ndarray | None = None, *, samples: int = 1000,
                iterations: int = 12, keep: float = 0.8, seed: int = 0) -> tuple[np.ndarray, float]:
    """A scan-to-rig rigid transform for a scan in any orientation and position: the scan's principal axes
    put onto the rig's in each of the 24 ways that keep them axes (they are ambiguous in sign and, for a head,
    nearly in order), and the identity; each refined by trimmed ICP of a sample of the scan's vertices onto the
    rig's vertices (Besl and McKay, "A Method for Registration of 3-D Shapes", IEEE PAMI 1992), point to plane
    when ``rig_normals`` are given (:func:`point_to_plane_step`: a smooth head leaves point-to-point ICP
    crawling along its curvature), the best three refined further; the best by the mean distance of the kept
    fraction. Returns the transform and that distance (stage units).

    The expression moves a part of the face and the scan misses some of the head (a neck cut, holes); the
    trimming leaves those out, and the solve refines the pose later on the skull."""
    rng = np.random.default_rng(seed)
    sample = scan[rng.choice(len(scan), min(samples, len(scan)), replace=False)]
    tree = cKDTree(rig)
    scan_centre, scan_axes = _principal_frame(sample)
    rig_centre, rig_axes = _principal_frame(rig)
    starts = [np.eye(4)]
    for axis_map in proper_axis_maps():
        start = np.eye(4)
        start[:3, :3] = rig_axes @ axis_map @ scan_axes.T
        start[:3, 3] = rig_centre - start[:3, :3] @ scan_centre
        starts.append(start)

    def refine(transform: np.ndarray, steps: int) -> tuple[np.ndarray, float]:
        for _ in range(steps):
            moved = apply(transform, sample)
            distance, nearest = tree.query(moved)
            mask = distance <= np.quantile(distance, keep)
            if rig_normals is None:
                update = procrustes(moved[mask], rig[nearest[mask]])
            else:
                update = point_to_plane_step(moved[mask], rig[nearest[mask]], rig_normals[nearest[mask]])
            transform = update @ transform
            if np.abs(update - np.eye(4)).max() < 1e-7:
                break
        distance = tree.query(apply(transform, sample))[0]
        return transform, float(np.sort(distance)[: max(1, int(keep * len(distance)))].mean())

    first = sorted((refine(start, iterations) for start in starts), key=lambda pair: pair[1])
    return min((refine(transform, 4 * iterations) for transform, _ in first[:3]), key=lambda pair: pair[1])


def surface_pose(points: np.ndarray, rig: np.ndarray, rig_normals: np.ndarray, *, samples: int = 5000,
                 iterations: int = 30, keep: float = 0.7, seed: int = 0) -> tuple[np.ndarray, float]:
    """A rigid correction (4x4) of ``points`` (a scan already about in rig space) onto the rig's surface:
    trimmed point-to-plane ICP (:func:`point_to_plane_step`) of a sample of them onto the rig's vertices and
    normals. Returns the correction and the mean point-to-plane distance of the kept fraction after it, which
    says whether the rig is the scan's shape at all (a neutral scan of the actor whose neutral the rig is)."""
    rng = np.random.default_rng(seed)
    sample = points[rng.choice(len(points), min(samples, len(points)), replace=False)]
    tree = cKDTree(rig)
    transform = np.eye(4)
    for _ in range(iterations):
        moved = apply(transform, sample)
        distance, nearest = tree.query(moved)
        mask = distance <= np.quantile(distance, keep)
        update = point_to_plane_step(moved[mask], rig[nearest[mask]], rig_normals[nearest[mask]])
        transform = update @ transform
        if np.abs(update - np.eye(4)).max() < 1e-8:
            break
    moved = apply(transform, sample)
    distance, nearest = tree.query(moved)
    plane = np.abs(((moved - rig[nearest]) * rig_normals[nearest]).sum(1))
    mask = distance <= np.quantile(distance, keep)
    return transform, float(plane[mask].mean())
