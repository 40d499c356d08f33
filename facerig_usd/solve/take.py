"""One mocap take solved on numpy arrays: the talk's "Part 3: Driving with Mocap" end to end.

Per frame: the head's rigid motion found from the rigid markers and taken out (:mod:`.head`), short gaps
filled (:func:`.frames.fill_gaps`), each marker's offset from the rig's rest ("current frame animation has
offset from neutral"), and per region ("do this for each region separately (8 times)") the non-negative
weights of the shapes whose joint offsets best make the region's marker offsets (:mod:`.nnls`), in 6 channels
per joint (Case 4) and at most ``weight_max`` (clamped, as the talk, or bounded). A marker in a long gap leaves
its rows out of its frames' systems: frames that miss the same markers share one matrix.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facerig_usd.solve.frames import fill_gaps, spikes
from facerig_usd.solve.head import MIN_RIGID_MARKERS, head_motion, remove_head_motion
from facerig_usd.solve.nnls import bounded_frames, nnls_frames, six_channel

__all__ = ["SolveRig", "TakeSolution", "solve_take", "evaluate_sites", "CHANNEL_MODES", "METHODS",
           "UnsolvableTake"]

CHANNEL_MODES = ("sixChannel", "threeChannel")
METHODS = ("nnls", "boundedLeastSquares", "leastSquares")


class UnsolvableTake(ValueError):
    """A take whose frames cannot be solved; the message names the frames and markers."""


@dataclass
class SolveRig:
    """What the solve needs of the rig, per marker site (M) and shape (S): rest positions (M, 3), which sites are
    rigid (M,), every shape's offset at every site (S, M, 3), the regions' vertex weights at the sites (M, R)
    and each site's region (M,): the one whose weight is largest there."""

    site_names: list[str]
    rest: np.ndarray
    rigid: np.ndarray
    shape_names: list[str]
    offsets: np.ndarray
    region_names: list[str]
    region_weights: np.ndarray
    site_region: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.site_region is None:
            self.site_region = np.argmax(self.region_weights, axis=1)


@dataclass
class TakeSolution:
    """A solved take at its own frames: (F, 4, 4) head motion (rig rest -> take), (F, R, S) regional weights,
    (F, M, 3) marker positions in the rig's rest frame (filled in short gaps, NaN where unknown), the masks of
    samples seen and filled, the rig's markers as the weights put them (F, M, 3), and the samples left out as
    outliers (F, M)."""

    head: np.ndarray
    weights: np.ndarray
    local: np.ndarray
    seen: np.ndarray
    filled: np.ndarray
    evaluated: np.ndarray
    outliers: np.ndarray

    @property
    def residual(self) -> np.ndarray:
        """(F, M) distance of the solved rig's marker to the take's on every seen sample, NaN elsewhere."""
        distance = np.linalg.norm(self.evaluated - self.local, axis=-1)
        return np.where(self.seen, distance, np.nan)


def evaluate_sites(rig: SolveRig, weights: np.ndarray) -> np.ndarray:
    """(F, M, 3) the rig's marker sites under regional weights (F, R, S): the rest plus every shape's offset,
    weighted per region by the region's vertex weight at the site (how the regional blendshapes add up)."""
    per_site = np.einsum("mr,frs->fms", rig.region_weights, weights)
    return rig.rest[None] + np.einsum("fms,smk->fmk", per_site, rig.offsets)


def _encode(offsets: np.ndarray, channels: str) -> np.ndarray:
    """(..., J, 3) offsets as the solve's rows: 6 channels per joint or plain xyz."""
    if channels == "sixChannel":
        return six_channel(offsets)
    return np.asarray(offsets, np.float64).reshape(*offsets.shape[:-2], -1)


def _solve_system(matrix: np.ndarray, targets: np.ndarray, method: str, weight_max: float) -> np.ndarray:
    """(S, F) weights of one shared system ``matrix`` (rows, S) for targets (rows, F)."""
    if method == "nnls":
        return np.minimum(nnls_frames(matrix, targets), weight_max)   # the talk: "I just clamped at the end"
    if method == "boundedLeastSquares":
        return bounded_frames(matrix, targets, upper=weight_max)
    solved, *_ = np.linalg.lstsq(matrix, targets, rcond=None)
    return np.clip(solved, 0.0, weight_max)


def solve_take(rig: SolveRig, positions: np.ndarray, *, channels: str = "sixChannel", method: str = "nnls",
               weight_max: float = 1.0, excluded: np.ndarray | None = None, max_gap: int = 10,
               outlier_scale: float = 6.0, outlier_rounds: int = 2,
               head_rounds: int = 6) -> TakeSolution:
    """Solve (F, M, 3) take positions of the rig's sites (NaN where the take has no sample: a gap, or a marker
    the take lacks). ``excluded`` (S,) marks shapes left out (their weights stay 0). A sample whose residual jumps
    above its neighbours' in time (:func:`.frames.spikes`, ``outlier_scale``) is an outlier (a reflection, a
    swapped label): it is left out and its frame solved again (``outlier_rounds`` times). Where the shapes
    move the rigid sites, the head is placed again on where the solved weights put them and the frames solved
    again, until the head moves less than a hundred-thousandth of the face's size (at most ``head_rounds``
    times). Raises
    :class:`UnsolvableTake` when a frame has fewer than :data:`MIN_RIGID_MARKERS` rigid markers, naming the
    first such frames."""
    if channels not in CHANNEL_MODES:
        raise ValueError(f"channels must be one of {CHANNEL_MODES}, not {channels!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    positions = np.asarray(positions, np.float64)
    frames, sites = positions.shape[:2]
    seen = np.isfinite(positions).all(-1)
    rigid = np.flatnonzero(rig.rigid)
    head, _ = head_motion(rig.rest[rigid], positions[:, rigid], seen[:, rigid].astype(np.float64))
    lost = np.flatnonzero(~np.isfinite(head).all((1, 2)))
    if len(lost):
        shown = ", ".join(str(f) for f in lost[:5]) + (f" and {len(lost) - 5} more" if len(lost) > 5 else "")
        raise UnsolvableTake(f"frame{'s' if len(lost) > 1 else ''} {shown}: fewer than {MIN_RIGID_MARKERS} of the "
                             f"rigid markers ({', '.join(rig.site_names[i] for i in rigid)}) seen, so the head "
                             "cannot be placed")
    active = np.ones(len(rig.shape_names), bool) if excluded is None else ~np.asarray(excluded, bool)
    # never finer than a thousandth of the face's size: a noise-free take is no reason to distrust its markers
    floor = 1e-3 * float(np.linalg.norm(np.ptp(rig.rest, axis=0)))
    moves_rigid = np.abs(rig.offsets[:, rigid]).max(initial=0.0) > 0
    weights = np.zeros((frames, len(rig.region_names), len(rig.shape_names)))
    for round_ in range(1 + head_rounds):
        if round_:
            # shapes that move the rigid sites a little (an aligned shape is never perfectly still on the skull):
            # place the head on where the solved rig puts them in this frame, not on the rest, until it settles
            previous = head
            head, _ = head_motion(evaluate_sites(rig, weights)[:, rigid], positions[:, rigid],
                                  seen[:, rigid].astype(np.float64))
            change = np.einsum("fij,mj->fmi", head[:, :3, :3] - previous[:, :3, :3], rig.rest[rigid]) + \
                (head[:, :3, 3] - previous[:, :3, 3])[:, None]
            if np.linalg.norm(change, axis=-1).max() < 1e-2 * floor:
                break
        local, filled = fill_gaps(remove_head_motion(positions, head), max_gap=max_gap)
        known = np.isfinite(local).all(-1)
        outliers = np.zeros_like(known)
        for attempt in range(1 + outlier_rounds):
            weights = _solve_regions(rig, local, known & ~outliers, active, channels, method, weight_max)
            if attempt == outlier_rounds:
                break
            residual = np.where(known, np.linalg.norm(evaluate_sites(rig, weights) - local, axis=-1), np.nan)
            flagged = outliers | spikes(np.where(outliers, np.nan, residual), scale=outlier_scale, floor=floor)
            if np.array_equal(flagged, outliers):
                break
            outliers = flagged
        if not moves_rigid:
            break
    known &= ~outliers
    return TakeSolution(head, weights, np.where(known[..., None], local, np.nan), seen & ~outliers, filled,
                        evaluate_sites(rig, weights), outliers)


def _solve_regions(rig: SolveRig, local: np.ndarray, use_samples: np.ndarray, active: np.ndarray, channels: str,
                   method: str, weight_max: float) -> np.ndarray:
    """(F, R, S) every region's weights from the samples in ``use_samples`` (F, M)."""
    frames = len(local)
    offsets = np.where(use_samples[..., None], local - rig.rest[None], 0.0)
    weights = np.zeros((frames, len(rig.region_names), len(rig.shape_names)))
    for r in range(len(rig.region_names)):
        members = np.flatnonzero(rig.site_region == r)
        if not len(members) or not active.any():
            continue
        patterns, group = np.unique(use_samples[:, members], axis=0, return_inverse=True)
        group = np.asarray(group).reshape(-1)
        for p, pattern in enumerate(patterns):
            use = members[pattern]
            chosen = np.flatnonzero(group == p)
            if not len(use):
                continue
            matrix = _encode(rig.offsets[active][:, use], channels).T             # (rows, S')
            targets = _encode(offsets[chosen][:, use], channels).T                 # (rows, f)
            weights[chosen[:, None], r, np.flatnonzero(active)[None]] = _solve_system(
                matrix, targets, method, weight_max).T
    return weights
