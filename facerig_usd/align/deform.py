"""The mesh solve of the talk's "Mesh solving" slides, one function per step, on numpy arrays.

For a bunch of iterations: :func:`solve_for_locators` (the rig's marker sites move to the scan's locators,
smoothly), :func:`lock_to_scan` (each vertex to the nearest point of the scan, unless too far or facing
away), :func:`pull_to_unexplained` (the other direction: scan the mesh does not reach pulls the mesh that
did not lock), :func:`relax_mesh` (Laplacian smoothing of the displacement from the neutral, which keeps the
neutral's detail); :func:`align_mesh` runs the loop on a schedule and stops on convergence.

The smooth deformation is the bi-Laplacian (thin-plate) energy with soft positional constraints, as in Botsch
and Sorkine, "On Linear Variational Surface Deformation Methods" (IEEE TVCG 2008); the Laplacian uses
cotangent weights (Meyer et al., "Discrete Differential-Geometry Operators for Triangulated 2-Manifolds", 2003).
Factorisations depend only on the rig and the constraint set, so :class:`RigSolver` caches them across
iterations and scans.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from facerig_usd.geometry.closest import ScanPoints
from facerig_usd.geometry.laplacian import cotangent_laplacian, cotangent_weights
from facerig_usd.geometry.mesh import geodesic_distances, vertex_normals
from facerig_usd.geometry.threads import threads

__all__ = ["RigSolver", "ScanSurface", "EyeContact", "solve_for_locators", "lock_to_scan",
           "pull_to_unexplained", "relax_mesh", "as_rigid_as_possible", "Schedule", "AlignResult", "align_mesh"]


class RigSolver:
    """The rig's operators and cached factorisations, shared by every scan of an actor."""

    def __init__(self, neutral: np.ndarray, triangles: np.ndarray) -> None:
        self.neutral = np.asarray(neutral, dtype=np.float64)
        self.triangles = np.asarray(triangles)
        self.laplacian = cotangent_laplacian(self.neutral, self.triangles)
        self.bilaplacian = (self.laplacian.T @ self.laplacian).tocsc()
        self.n = len(self.neutral)
        self._cache: dict = {}

    @functools.cached_property
    def neutral_normals(self) -> np.ndarray:
        """(V, 3) the neutral's vertex normals."""
        return vertex_normals(self.neutral, self.triangles)

    @functools.cached_property
    def cotangent_weights(self) -> sp.csr_matrix:
        """(V, V) the neutral's symmetric cotangent edge weights."""
        return cotangent_weights(self.neutral, self.triangles)

    @functools.cached_property
    def neutral_surface(self) -> ScanPoints:
        """Closest points on the neutral."""
        return ScanPoints(self.neutral, self.triangles)

    def _factor(self, key, matrix_fn, keep: bool = True):
        if key in self._cache:
            return self._cache[key]
        # the systems are symmetric positive definite: a symmetric fill-reducing order and no pivoting (an
        # LDL^T in effect) factor them several times faster than SuperLU's default column order
        solve = splu(matrix_fn().tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True}).solve
        if keep:
            self._cache[key] = solve
        return solve

    def deform(self, current: np.ndarray, sites: np.ndarray, targets: np.ndarray, weight: float | np.ndarray,
               keep: bool = True) -> np.ndarray:
        """argmin_x |L (x - current)|^2 + sum_i weight_i^2 |x_site_i - target_i|^2 (+ a tiny pull to
        ``current`` that keeps parts without constraints where they are); ``weight`` is one for all sites or
        one per site. ``keep``: cache the factorisation for this constraint set (the locators' sets recur
        across iterations; a one-off set need not stay)."""
        sites = np.asarray(sites, dtype=np.int64)
        squared = np.broadcast_to(np.asarray(weight, dtype=np.float64) ** 2, (len(sites),))
        eps = 1e-9

        def matrix():
            select = sp.coo_matrix((squared, (sites, sites)), shape=(self.n, self.n))
            return self.bilaplacian + select + eps * sp.identity(self.n)

        solve = self._factor(("deform", squared.tobytes(), sites.tobytes()), matrix, keep)
        # solve for the increment, not the points: the same minimiser without the cancellation of
        # bilaplacian @ current, which is large next to the change a locator asks for
        rhs = np.zeros_like(current)
        rhs[sites] = squared[:, None] * (targets - current[sites])
        return current + solve(rhs)

    def site_geodesics(self, sites: np.ndarray) -> np.ndarray:
        """(M, M) distances along the neutral's edges between the ``sites`` (cached per site set)."""
        key = ("geodesic", np.asarray(sites).tobytes())
        if key not in self._cache:
            self._cache[key] = geodesic_distances(self.neutral, self.triangles, sites)[:, sites]
        return self._cache[key]

    def _rings(self, sites: np.ndarray) -> np.ndarray:
        """(M, K) each site's one-ring neighbours, padded with the site itself (cached per site set)."""
        key = ("rings", np.asarray(sites).tobytes())
        if key not in self._cache:
            if "adjacency" not in self._cache:
                edges = np.concatenate([self.triangles[:, [0, 1]], self.triangles[:, [1, 2]],
                                        self.triangles[:, [2, 0]]])
                edges = np.concatenate([edges, edges[:, ::-1]])
                adjacency = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(self.n, self.n))
                adjacency.sum_duplicates()
                self._cache["adjacency"] = adjacency
            adjacency = self._cache["adjacency"]
            sites = np.asarray(sites, np.int64)
            counts = np.diff(adjacency.indptr)[sites]
            width = max(int(counts.max()) if len(sites) else 1, 1)
            rings = np.repeat(sites[:, None], width, axis=1)
            slot = np.arange(width)[None, :] < counts[:, None]
            first = np.repeat(adjacency.indptr[sites], counts)
            rings[slot] = adjacency.indices[first + np.arange(len(first)) - np.repeat(np.cumsum(counts) - counts,
                                                                                   counts)]
            self._cache[key] = rings
        return self._cache[key]

    def deformation_gradients(self, current: np.ndarray, sites: np.ndarray) -> np.ndarray:
        """(M, 3, 3) the least-squares deformation gradient of each site's one-ring, neutral edges to
        ``current`` edges."""
        rings = self._rings(sites)
        rest = self.neutral[rings] - self.neutral[sites][:, None]            # (M, K, 3)
        moved = current[rings] - current[sites][:, None]
        cross = np.einsum("mki,mkj->mij", moved, rest)                      # sum_k moved_k rest_k^T
        gram = np.einsum("mki,mkj->mij", rest, rest)
        return cross @ np.linalg.pinv(gram, rcond=1e-6)

    def transport(self, current: np.ndarray, sites: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Offsets (M, 3) from each site vertex on the neutral, carried onto ``current``: times the least-squares
        deformation gradient of the site's one-ring (:meth:`deformation_gradients`), so an offset along the skin
        turns and stretches with it."""
        return np.einsum("mij,mj->mi", self.deformation_gradients(current, sites), offsets)

    def smooth_displacement(self, displacement: np.ndarray, strength: float) -> np.ndarray:
        """(I + strength L^T L)^-1 displacement: the implicit Laplacian relaxation of a displacement field."""
        solve = self._factor(("relax", strength), lambda: sp.identity(self.n) + strength * self.bilaplacian)
        return solve(np.ascontiguousarray(displacement))


UNEXPLAINED_SAMPLES = 100_000  # scan vertices, at most, that pull_to_unexplained tests: on a dense scan every
# n-th vertex, still several samples per rig edge


@dataclass
class ScanSurface:
    """A scan for closest-point queries: a KD-tree over its vertices with their normals.

    The closest point is the projection onto the tangent plane of the nearest scan vertex, which is within
    (spacing^2 x curvature) of the true closest point: a fraction of the noise at scan densities."""

    points: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray = field(init=False)
    tree: cKDTree = field(init=False)
    _exact: ScanPoints | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.normals = vertex_normals(self.points, self.triangles)
        used = np.zeros(len(self.points), bool)
        used[self.triangles.ravel()] = True
        self.tree_vertices = np.flatnonzero(used)  # the scan vertices in the tree (those of a triangle)
        # sliding-midpoint splits, not medians: half the build of a million points, queries as fast
        self.tree = cKDTree(self.points[self.tree_vertices], balanced_tree=False)
        stride = max(1, int(np.ceil(len(self.tree_vertices) / UNEXPLAINED_SAMPLES)))
        self.samples = self.tree_vertices[::stride]  # the scan vertices pull_to_unexplained looks at

    def closest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points, their normals and distances for (Q, 3) queries."""
        _, nearest = self.tree.query(queries, k=1, workers=threads())
        nearest = self.tree_vertices[nearest]
        q, n = self.points[nearest], self.normals[nearest]
        projected = queries - ((queries - q) * n).sum(1, keepdims=True) * n
        return projected, n, np.linalg.norm(projected - queries, axis=1)

    def exact(self) -> ScanPoints:
        """True closest points with their scan triangles (built on first use, sharing the KD-tree): the
        tangent plane of :meth:`closest` does not see a hole in the scan beside its nearest vertex."""
        if self._exact is None:
            self._exact = ScanPoints(self.points, self.triangles, self.tree, self.tree_vertices)
        return self._exact


@dataclass(frozen=True)
class EyeContact:
    """The skin that rests on an eyeball (the eyelids) and slides on it: each such vertex keeps its
    neutral distance from its eyeball's centre. The eyeballs are rigid with the skull, so in rig space they are
    where the rig has them in every scan, and a lid that opens, closes or is pushed up by the cheek moves over
    the globe, not off it. Without this the smooth deformation carries a smile's rising cheek into the lower
    lid's margin, and the lock, along the normal, leaves the margin bunched on the outer lid where the truth rolls
    in against the eye (benchmarks/HISTORY.md: on a tuning seed the truth keeps that distance to 0.01 mm, median,
    and the aligned margin had drifted 0.37 mm out)."""

    vertices: np.ndarray     # (K,) rig vertices
    centres: np.ndarray      # (K, 3) their eyeball's centre
    distances: np.ndarray    # (K,) their distance from it on the neutral

    @classmethod
    def build(cls, neutral: np.ndarray, spheres: list[tuple[np.ndarray, float]], within: float
              ) -> EyeContact | None:
        """The neutral's vertices within ``within`` of an eyeball's sphere ((centre, radius) each), or None."""
        if within <= 0:
            return None
        neutral = np.asarray(neutral, np.float64)
        taken = np.zeros(len(neutral), bool)
        vertices, centres, distances = [], [], []
        for centre, radius in spheres:
            distance = np.linalg.norm(neutral - np.asarray(centre, np.float64), axis=1)
            near = np.flatnonzero((np.abs(distance - radius) < within) & ~taken)
            taken[near] = True
            vertices.append(near)
            centres.append(np.broadcast_to(np.asarray(centre, np.float64), (len(near), 3)))
            distances.append(distance[near])
        if not sum(len(v) for v in vertices):
            return None
        return cls(np.concatenate(vertices), np.concatenate(centres), np.concatenate(distances))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``points`` with the resting vertices moved along their eyeball's radius back to their distance."""
        out = points.copy()
        radial = out[self.vertices] - self.centres
        length = np.maximum(np.linalg.norm(radial, axis=1), 1e-12)
        out[self.vertices] = self.centres + radial * (self.distances / length)[:, None]
        return out


def solve_for_locators(solver: RigSolver, current: np.ndarray, sites: np.ndarray, locators: np.ndarray,
                       weight: float = 10.0, normals: np.ndarray | None = None) -> np.ndarray:
    """SolveForLocators(): deform the mesh smoothly so that its marker-site vertices reach the locators.

    With ``normals`` (of the current mesh) only the tangential part of each site's way to its locator is asked
    for: once the mesh is locked to the scan, the scan owns the normal direction, and interpolating the
    locators' own noise along differently oriented normals would push the skin sideways."""
    targets = locators
    if normals is not None:
        step = locators - current[sites]
        n = normals[sites]
        targets = current[sites] + step - (step * n).sum(1, keepdims=True) * n
    return solver.deform(current, sites, targets, weight)


def lock_to_scan(current: np.ndarray, normals: np.ndarray, scan: ScanSurface, *, max_distance: float,
                 max_angle_degrees: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """LockToScan(): move each vertex to the nearest point on the scan. Pairs farther than ``max_distance`` or
    whose normals differ by more than ``max_angle_degrees`` (holes, the mouth interior) are left alone.
    Returns the new points and the mask of locked vertices."""
    closest, scan_normals, distance = scan.closest(current)
    agree = (normals * scan_normals).sum(1) > np.cos(np.radians(max_angle_degrees))
    ok = (distance < max_distance) & agree
    out = current.copy()
    # along the vertex normal only, to where that line meets the scan's tangent plane: the nearest point of a
    # noisy scan also slides sideways, and where a vertex sits on the skin is what the locators and the smooth
    # deformation say, not the noise
    facing = np.maximum((normals * scan_normals).sum(1, keepdims=True), 1e-3)
    offset = ((closest - current) * scan_normals).sum(1, keepdims=True) / facing * normals
    out[ok] = current[ok] + offset[ok]
    return out, ok


def pull_to_unexplained(current: np.ndarray, normals: np.ndarray, scan: ScanSurface, locked: np.ndarray,
                        triangles: np.ndarray, *, min_distance: float, max_distance: float,
                        max_angle_degrees: float = 60.0) -> np.ndarray:
    """The scan-to-mesh half of a two-sided correspondence, which LockToScan (mesh to scan) lacks: a scan point
    (of ``scan.samples``) in front of the mesh (along its normal), farther than ``min_distance`` from it but
    within ``max_distance``, whose normal agrees with the mesh's there, and whose closest mesh point lies in a
    triangle none of whose vertices locked, moves that triangle's vertices towards it (each vertex by the mean
    of the offsets, weighted by its barycentric coordinate, where those weights sum to at least a half).

    LockToScan alone cannot find skin the mesh is not near: a pucker rolls the lower lip's inner band out of
    the mouth, the mesh's band stays tucked behind the outer lip, too far and facing away to lock, and the scan
    of the rolled-out band has no vertex to claim it. Only scan in front pulls: unlocked mesh in front of the
    scan is mostly skin over a hole of it (lips over the open mouth), and the scan behind is the mouth's
    inside."""
    # only scan points whose nearest mesh vertex did not lock can have their closest point in a triangle that
    # did not: a KD-tree query leaves the exact closest points to those few (most of the rig locks)
    samples = scan.samples[~locked[cKDTree(current).query(scan.points[scan.samples], workers=threads())[1]]]
    if not len(samples):
        return current
    points, scan_normals = scan.points[samples], scan.normals[samples]
    tri, bary, distance = ScanPoints(current, triangles).closest(points)
    corners = triangles[tri]
    on_mesh = (bary[:, :, None] * current[corners]).sum(1)
    mesh_normals = (bary[:, :, None] * normals[corners]).sum(1)
    mesh_normals /= np.maximum(np.linalg.norm(mesh_normals, axis=1, keepdims=True), 1e-12)
    agree = (mesh_normals * scan_normals).sum(1) > np.cos(np.radians(max_angle_degrees))
    outward = ((points - on_mesh) * mesh_normals).sum(1) > 0
    use = (distance > min_distance) & (distance < max_distance) & agree & outward & ~locked[corners].any(1)
    out = current.copy()
    if not use.any():
        return out
    offset = points[use] - on_mesh[use]
    total, weight = np.zeros_like(current), np.zeros(len(current))
    for k in range(3):
        np.add.at(total, corners[use, k], bary[use, k:k + 1] * offset)
        np.add.at(weight, corners[use, k], bary[use, k])
    pulled = weight >= 0.5
    out[pulled] += total[pulled] / weight[pulled, None]
    return out


def relax_mesh(solver: RigSolver, current: np.ndarray, strength: float = 0.5, rest: np.ndarray | None = None
               ) -> np.ndarray:
    """RelaxMesh(): Laplacian smoothing of the displacement from the neutral, so the neutral's own detail (its
    Laplacian coordinates) is kept: a mesh equal to the neutral is left unchanged. ``rest``: another shape to
    relax around instead of the neutral (a mesh already aligned and refined, whose detail is to be kept)."""
    rest = solver.neutral if rest is None else rest
    return rest + solver.smooth_displacement(current - rest, strength)


def as_rigid_as_possible(solver: RigSolver, current: np.ndarray, free: np.ndarray, scan: ScanSurface, *,
                         data_weight: float = 1.0, max_distance: float = 2.0, iterations: int = 10) -> np.ndarray:
    """``current`` with its ``free`` vertices (a (V,) mask) re-solved as rigidly as possible from the neutral,
    the others held: Sorkine and Alexa, "As-Rigid-As-Possible Surface Modeling" (SGP 2007), its local step
    (each vertex's best rotation of its cotangent-weighted one-ring, neutral to current, by SVD) alternated with
    its global step (the Poisson system for the free vertices), each free vertex also pulled to its closest scan
    point within ``max_distance``, with ``data_weight`` times its cotangent degree.

    The bi-Laplacian deformation is linear: it follows a rotation of the whole mesh but not a strip of skin that
    rolls (a lip's inner band turning out as the jaw opens), which it smears along the skin; where no dot and no
    texture says where the skin went, the skin keeping its shape is the better guess."""
    free = np.asarray(free, bool)
    chosen = np.flatnonzero(free)
    if not len(chosen):
        return current
    held = np.flatnonzero(~free)
    weights = solver.cotangent_weights
    coo = weights.tocoo()
    # only the edges of the free vertices and their neighbours' rings enter the global step
    near = free.copy()
    near[coo.col[free[coo.row]]] = True
    edges = near[coo.row]
    start, end, weight = coo.row[edges], coo.col[edges], coo.data[edges]
    degree = np.asarray(weights.sum(axis=1)).ravel()
    laplacian = (sp.diags(degree) - weights).tocsr()
    system = laplacian[chosen][:, chosen]
    coupling = laplacian[chosen][:, held]
    rest_edges = solver.neutral[start] - solver.neutral[end]
    out = current.copy()
    rotations = np.tile(np.eye(3), (solver.n, 1, 1))
    for _ in range(iterations):
        moved_edges = out[start] - out[end]
        covariance = np.zeros((solver.n, 3, 3))
        np.add.at(covariance, start, weight[:, None, None] * moved_edges[:, :, None] * rest_edges[:, None, :])
        u, _, vt = np.linalg.svd(covariance[near])
        flip = np.linalg.det(u @ vt) < 0
        u[flip, :, 2] *= -1
        rotations[near] = u @ vt
        rhs_all = np.zeros((solver.n, 3))
        np.add.at(rhs_all, start, (0.5 * weight)[:, None]
                  * np.einsum("eij,ej->ei", rotations[start] + rotations[end], rest_edges))
        rhs = rhs_all[chosen] - coupling @ out[held]
        closest, _, distance = scan.closest(out[chosen])
        # to the closest point, not its tangent plane: where the texture left a vertex the bi-Laplacian put it,
        # and the skin's shape alone is a weaker guess than that where the skin stretches (a smile's lips); the
        # tangent plane, which lets the skin slide freely, measured worse there (benchmarks/HISTORY.md)
        pull = np.where(distance < max_distance, data_weight * degree[chosen], 0.0)
        matrix = (system + sp.diags(pull + 1e-9)).tocsc()
        out[chosen] = splu(matrix, permc_spec="MMD_AT_PLUS_A").solve(rhs + pull[:, None] * closest)
    return out


@dataclass(frozen=True)
class Schedule:
    """Iteration schedule of :func:`align_mesh`: per iteration, locator weight, lock distance and relax strength
    (the last values repeat until convergence or ``max_iterations``)."""

    locator_weight: tuple[float, ...] = (3.0, 5.0, 10.0, 10.0)
    lock_distance: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
    relax_strength: tuple[float, ...] = (2.0, 1.0, 0.5, 0.2)
    tangential_after: int = 2  # from this iteration on, locators pull along the surface only
    unexplained_distance: float = 1.0  # scan this far from the mesh pulls unlocked mesh (0: no pull)
    max_iterations: int = 12
    tolerance: float = 1e-3  # stop when no vertex moved more than this (stage units) in an iteration

    def at(self, iteration: int) -> tuple[float, float, float]:
        pick = lambda values: values[min(iteration, len(values) - 1)]  # noqa: E731
        return pick(self.locator_weight), pick(self.lock_distance), pick(self.relax_strength)


@dataclass
class AlignResult:
    points: np.ndarray
    iterations: int
    converged: bool
    residual: np.ndarray        # distance of every vertex to the scan before the last lock (inf: not locked)
    locked: np.ndarray          # vertices locked in the last iteration
    locator_residual: float     # mean distance of the marker sites to their locators


def align_mesh(solver: RigSolver, scan: ScanSurface, sites: np.ndarray, locators: np.ndarray,
               schedule: Schedule = Schedule(), start: np.ndarray | None = None, rest: np.ndarray | None = None,
               offsets: np.ndarray | None = None, eye_contact: EyeContact | None = None) -> AlignResult:
    """The talk's loop: SolveForLocators, LockToScan (with :func:`pull_to_unexplained`, unless the schedule
    turns it off), RelaxMesh (around ``rest``, default the neutral), iterated on ``schedule``; then a last
    lock so the result lies on the scan. ``offsets`` (M, 3): where each locator lies from its site vertex on
    the neutral (a dot painted beside its vertex), carried onto the mesh of each iteration
    (:meth:`RigSolver.transport`), so the site vertex is asked to lie beside its locator, not on it.
    ``eye_contact``: the skin that slides on the eyeballs, put back on them after every lock."""
    rests_on_eyes = eye_contact.apply if eye_contact is not None else (lambda mesh: mesh)
    current = solver.neutral.copy() if start is None else start.copy()
    offsets = np.zeros((len(sites), 3)) if offsets is None else np.asarray(offsets, float)

    def shifted(mesh: np.ndarray) -> np.ndarray:
        """Where the site vertices should be on ``mesh``: beside their locators by the carried offsets."""
        return locators - solver.transport(mesh, sites, offsets) if offsets.any() else locators
    # The directions to lock along: normals of the smooth deformation the locators alone ask for. The current
    # mesh's own normals tilt with every bump the lock finds, and moving along them slides the skin sideways.
    carrier = solver.deform(solver.neutral, sites, locators - offsets, 10.0) if len(sites) else solver.neutral
    directions = vertex_normals(carrier, solver.triangles)
    converged = False
    iteration = 0
    locked = np.zeros(len(current), bool)
    for iteration in range(schedule.max_iterations):
        weight, distance, strength = schedule.at(iteration)
        before = current
        tangential = directions if iteration >= schedule.tangential_after else None
        current = solve_for_locators(solver, current, sites, shifted(current), weight, tangential)
        current, locked = lock_to_scan(current, directions, scan, max_distance=distance)
        current = rests_on_eyes(current)
        if schedule.unexplained_distance > 0:
            current = pull_to_unexplained(current, directions, scan, locked, solver.triangles,
                                          min_distance=schedule.unexplained_distance, max_distance=distance)
        current = relax_mesh(solver, current, strength, rest)
        if iteration >= len(schedule.lock_distance) - 1 and np.abs(current - before).max() < schedule.tolerance:
            converged = True
            break
    weight, distance, _ = schedule.at(iteration)
    current = solve_for_locators(solver, current, sites, shifted(current), weight, directions)
    # the residual: how far the smooth solution is from the scan, before the last lock puts it there
    _, _, residual = scan.closest(current)
    current, locked = lock_to_scan(current, directions, scan, max_distance=distance)
    current = rests_on_eyes(current)
    residual = np.where(locked, residual, np.inf)
    locator_residual = float(np.linalg.norm(current[sites] - shifted(current), axis=1).mean()) if len(sites) else 0.0
    return AlignResult(current, iteration + 1, converged, residual, locked, locator_residual)
