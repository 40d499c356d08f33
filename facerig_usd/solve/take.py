"""One mocap take solved on numpy arrays: the talk's "Part 3: Driving with Mocap" end to end.

Per frame: the head's rigid motion found from the rigid markers and taken out (:mod:`.head`), short gaps
filled (:func:`.frames.fill_gaps`), each marker's offset from the rig's rest ("current frame animation has
offset from neutral"), and per region ("do this for each region separately (8 times)") the non-negative
weights of the shapes whose joint offsets best make the region's marker offsets (:mod:`.nnls`), in 6 channels
per joint (Case 4) and at most ``weight_max`` (clamped, as the talk, or bounded). A marker in a long gap leaves
its rows out of its frames' systems: frames that miss the same markers share one matrix.

A region's markers alone are few for the shapes that move them (ICT's 130 dots in 8 regions: 1 to 41 a
region, for 39 shapes), so its weights fit its markers' noise, and where two regions' weights then differ the rig
blends them (the regional shapes overlap) into markers that neither fitted. So by default the whole face is
solved first, with every marker, and each region's solve is drawn towards that answer: Tikhonov
regularisation with a non-zero prior (Tikhonov and Arsenin 1977; the "ridge towards a prior" of Bayesian
least squares), rows ``sqrt(strength * |A_s|^2) (w_s - w_whole,s)`` per shape ``s``: at the default 0.1 a
shape's whole-face weight counts a tenth of its own motion on the region's markers. Where the region's
markers determine a weight, it keeps 1 / 1.1 of its own answer (a left-only smile on a symmetric smile shape
stays one-sided); where they do not (shapes that move the region's few markers alike), the whole face
decides. ``region_prior=0`` is the talk's independent regions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facerig_usd.solve.frames import fill_gaps, spikes
from facerig_usd.solve.head import MIN_RIGID_MARKERS, head_motion, remove_head_motion
from facerig_usd.solve.nnls import bounded_systems, nnls_systems, six_channel

__all__ = ["SolveRig", "TakeSolution", "solve_take", "evaluate_sites", "unseen_shapes", "marker_energy_share",
           "take_marker_weights", "site_trust", "CHANNEL_MODES", "METHODS", "UnsolvableTake", "MARKER_TUKEY", "FLAGGED_BELOW"]

CHANNEL_MODES = ("threeChannel", "sixChannel")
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
    tracked: "SolveRig | None" = None
    """The joint sites without a dot (eyelid margins, inner lips) that a take may give tracked points for."""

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
    tracked: np.ndarray | None = None
    """(F, T, 3) the tracked joint sites in the rig's rest frame (filled in short gaps, NaN where unknown)."""
    marker_weights: np.ndarray | None = None
    """(M,) each marker's take-wide robust weight (:func:`take_marker_weights`): 1 trusted, 0 left out; its rows
    were weighted by this times the ``site_trust`` the solve was given."""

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


def marker_energy_share(marker_offsets: np.ndarray, joint_offsets: np.ndarray) -> np.ndarray:
    """(S,) each shape's share of its motion's energy (sum of squared offsets) at the marker sites
    (``marker_offsets``, (S, M, 3)) against those and the joint sites without a dot (``joint_offsets``, (S, J,
    3)); 1 for a shape that moves neither."""
    seen = (np.asarray(marker_offsets, np.float64) ** 2).sum(axis=(-1, -2))
    total = seen + (np.asarray(joint_offsets, np.float64) ** 2).sum(axis=(-1, -2))
    return np.where(total > 0, seen / np.maximum(total, 1e-300), 1.0)


def unseen_shapes(marker_offsets: np.ndarray, joint_offsets: np.ndarray, min_share: float) -> np.ndarray:
    """(S,) the shapes the markers barely see: whose motion at the marker sites (``marker_offsets``, (S, M, 3))
    holds less than ``min_share`` of their motion's energy (sum of squared offsets) at those sites and the
    joint sites without a dot (``joint_offsets``, (S, J, 3): the eyelid margins, the inner lips). The talk
    leaves those to the joints ("Ignore blendshapes for eyelids and lips / Just use joint animation"): a
    weight the markers do not see is one the solve would guess. Energy, not the largest offset: an aligned
    shape carries a few tenths of a millimetre of error at every dot, up to 1.3 mm at some, which a largest
    offset takes for motion. On the ICT-FaceKit rig the blinks and eye-wides put at most 0.11% of their
    energy on the dots, every other shape over 44% (`bench_solve.py --quick`); aligned from 60k and 200k scans
    with 512-texel textures, the blink 8% and 13% (a one-off diagnostic, benchmarks/HISTORY.md)."""
    return marker_energy_share(marker_offsets, joint_offsets) < min_share


MARKER_TUKEY = 4.685
"""Tukey's biweight constant (95% efficiency under Gaussian noise; Holland and Welsch 1977)."""
FLAGGED_BELOW = 0.5
"""A marker whose take-wide weight ends below this is named in the take's summary."""


def take_marker_weights(residual: np.ndarray, floor: float, *, groups: np.ndarray | None = None,
                        tukey: float = MARKER_TUKEY, min_seen: float = 0.1) -> np.ndarray:
    """(M,) one robust weight per marker over the whole take, from the (F, M) residuals of the solved rig (NaN
    where a sample is not used): Tukey's biweight (as the head's fit weighs its markers across one frame,
    Holland and Welsch 1977) of each marker's median residual over the take, against a scale: the median of
    those medians over the take, or over the marker's group (``groups`` (M,), its region) where that is larger,
    and at least ``floor``. A sample that jumps is an outlier of its frame; a marker whose residual stays high
    for the whole take (an offset the shapes have wrong, a slipped marker, a label swapped for the take) gets a
    low weight here; a region whose markers all fit worse than the face's (its shapes cannot make what its
    markers do) is not emptied by it. Markers seen in under ``min_seen`` of the frames keep 1."""
    residual = np.asarray(residual, np.float64)
    seen = np.isfinite(residual)
    counts = seen.sum(0)
    typical = np.full(residual.shape[1], np.nan)
    some = counts > 0
    typical[some] = np.nanmedian(residual[:, some], axis=0)
    judged = np.isfinite(typical) & (counts >= max(1, min_seen * len(residual)))
    if not judged.any():
        return np.ones(residual.shape[1])
    scale = np.full(residual.shape[1], max(float(np.median(typical[judged])), floor))
    if groups is not None:
        groups = np.asarray(groups)
        for group in np.unique(groups[judged]):
            members = judged & (groups == group)
            scale[groups == group] = np.maximum(scale[groups == group], float(np.median(typical[members])))
    u = np.where(judged, typical / (tukey * scale), 0.0)
    return np.where(u < 1.0, (1.0 - u ** 2) ** 2, 0.0)


def site_trust(confidence: np.ndarray, active: np.ndarray, site_region: np.ndarray, *,
               trust_inferred: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far to trust each marker site's rows, from how far the scans showed the active shapes' offsets there
    (``confidence`` (S, M) in [0, 1], :data:`facerig_usd.actor.OBSERVED_BY_DOT` ...): the lowest confidence of
    any active shape (``active`` (S,)) at the site, so that a site whose offset some shape only inferred (0: skin
    past a scan's border) is left out; unless ``trust_inferred``, or its region (``site_region`` (M,)) has no
    site any better, where they are kept at 1 (nothing else speaks for that region). Returns (trust (M,), the
    sites left out (M,), the inferred sites kept for want of others (M,))."""
    confidence = np.asarray(confidence, np.float64)
    if not active.any() or trust_inferred:
        ones = np.ones(confidence.shape[1])
        return ones, np.zeros(len(ones), bool), np.zeros(len(ones), bool)
    trust = confidence[active].min(axis=0)
    out = trust == 0.0
    kept = np.zeros_like(out)
    for region in np.unique(site_region):
        members = site_region == region
        if out[members].all():
            kept |= members
    trust = np.where(kept, 1.0, trust)
    return trust, out & ~kept, kept


def _encode(offsets: np.ndarray, channels: str) -> np.ndarray:
    """(..., J, 3) offsets as the solve's rows: 6 channels per joint or plain xyz."""
    if channels == "sixChannel":
        return six_channel(offsets)
    return np.asarray(offsets, np.float64).reshape(*offsets.shape[:-2], -1)


def _solve_systems(systems: list[tuple[np.ndarray, np.ndarray]], method: str, weight_max: float) -> list[np.ndarray]:
    """Every shared system's (S, F) weights: ``matrix`` (rows, S) for targets (rows, F), solved together."""
    if method == "nnls":     # the talk: "I just clamped at the end"
        return [np.minimum(w, weight_max) for w in nnls_systems(systems)]
    if method == "boundedLeastSquares":
        return bounded_systems(systems, upper=weight_max)
    return [np.clip(np.linalg.lstsq(matrix, targets, rcond=None)[0], 0.0, weight_max) for matrix, targets in systems]


def solve_take(rig: SolveRig, positions: np.ndarray, *, channels: str = "threeChannel", method: str = "nnls",
               weight_max: float = 1.0, excluded: np.ndarray | None = None, max_gap: int = 10,
               region_prior: float = 0.1, joint_driven: np.ndarray | None = None,
               tracked: np.ndarray | None = None, outlier_scale: float = 6.0, outlier_rounds: int = 2,
               head_rounds: int = 6, marker_rounds: int = 4, site_trust: np.ndarray | None = None) -> TakeSolution:
    """Solve (F, M, 3) take positions of the rig's sites (NaN where the take has no sample: a gap, or a marker
    the take lacks). ``excluded`` (S,) marks shapes left out (their weights stay 0). A sample whose residual jumps
    above its neighbours' in time (:func:`.frames.spikes`, ``outlier_scale``) is an outlier (a reflection, a
    swapped label): it is left out and its frame solved again (``outlier_rounds`` times). Where the shapes
    move the rigid sites, the head is placed again on where the solved weights put them and the frames solved
    again, until the head moves less than a hundred-thousandth of the face's size (at most ``head_rounds``
    times). ``joint_driven`` (S,) marks shapes left out of the markers' solve and left to the joints (the
    eyelids': :func:`unseen_shapes`); with ``tracked`` (F, T, 3), take positions of ``rig.tracked``'s joint
    sites (NaN where the tracker lost them), those shapes' weights are fitted to what the tracked joints do
    beyond the solved shapes ("find weights for shapes that match joint animation"), the same in every
    region; without, they stay 0. Each marker's rows are weighted by ``site_trust`` (M,) in [0, 1] (how far
    the scans showed its offsets; default 1) times its take-wide robust weight, found again after each solve
    (:func:`take_marker_weights`, at most ``marker_rounds`` times; 0 trusts every marker alike). Raises
    :class:`UnsolvableTake` when a frame has fewer than :data:`MIN_RIGID_MARKERS` rigid markers, naming the
    first such frames."""
    if channels not in CHANNEL_MODES:
        raise ValueError(f"channels must be one of {CHANNEL_MODES}, not {channels!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    if not (np.isfinite(region_prior) and region_prior >= 0):
        raise ValueError(f"region_prior must be a finite number >= 0, not {region_prior!r}")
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
    driven = np.zeros(len(rig.shape_names), bool) if joint_driven is None else np.asarray(joint_driven, bool)
    driven &= active
    active &= ~driven
    # never finer than a thousandth of the face's size: a noise-free take is no reason to distrust its markers
    floor = 1e-3 * float(np.linalg.norm(np.ptp(rig.rest, axis=0)))
    moves_rigid = np.abs(rig.offsets[:, rigid]).max(initial=0.0) > 0
    weights = np.zeros((frames, len(rig.region_names), len(rig.shape_names)))
    trust = np.ones(sites) if site_trust is None else np.clip(np.asarray(site_trust, np.float64), 0.0, 1.0)
    robust = np.ones(sites)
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
            weights = _solve_regions(rig, local, known & ~outliers, active, channels, method, weight_max,
                                     region_prior, trust * robust)
            if attempt == outlier_rounds:
                break
            residual = np.where(known, np.linalg.norm(evaluate_sites(rig, weights) - local, axis=-1), np.nan)
            flagged = outliers | spikes(np.where(outliers, np.nan, residual), scale=outlier_scale, floor=floor)
            if np.array_equal(flagged, outliers):
                break
            outliers = flagged
        for _ in range(marker_rounds):      # iteratively reweighted: each marker by its residual over the take
            residual = np.where(known & ~outliers, np.linalg.norm(evaluate_sites(rig, weights) - local, axis=-1),
                                np.nan)
            updated = take_marker_weights(residual, floor, groups=rig.site_region)
            if np.abs(updated - robust).max() < 1e-3:
                break
            robust = updated
            weights = _solve_regions(rig, local, known & ~outliers, active, channels, method, weight_max,
                                     region_prior, trust * robust)
        if not moves_rigid:
            break
    known &= ~outliers
    tracked_local = None
    if tracked is not None and rig.tracked is not None:
        tracked_local, _ = fill_gaps(remove_head_motion(np.asarray(tracked, np.float64), head), max_gap=max_gap)
        if driven.any():
            weights = _solve_tracked(rig.tracked, tracked_local, weights, driven, channels, method, weight_max)
    return TakeSolution(head, weights, np.where(known[..., None], local, np.nan), seen & ~outliers, filled,
                        evaluate_sites(rig, weights), outliers, tracked_local, robust)


def _solve_tracked(joints: SolveRig, local: np.ndarray, weights: np.ndarray, driven: np.ndarray, channels: str,
                   method: str, weight_max: float) -> np.ndarray:
    """``weights`` (F, R, S) with the ``driven`` shapes' fitted, one weight a frame in every region, to the
    tracked joints' motion (``local``, (F, T, 3), NaN where unknown) beyond what the solved shapes put there."""
    seen = np.isfinite(local).all(-1)
    beyond = np.where(seen[..., None], local - evaluate_sites(joints, weights), 0.0)
    moves = np.linalg.norm(joints.offsets[driven], axis=-1).max(axis=-1, initial=0.0) > 0
    columns = np.flatnonzero(driven)[moves]
    if not len(columns):
        return weights
    use = np.zeros(len(joints.shape_names), bool)
    use[columns] = True
    fitted = _solve_sites(joints, beyond, seen, np.arange(len(joints.site_names)), use, channels, method, weight_max)
    out = weights.copy()
    out[:, :, columns] = fitted[:, None, :]
    return out


def _solve_sites(rig: SolveRig, offsets: np.ndarray, use_samples: np.ndarray, members: np.ndarray,
                 active: np.ndarray, channels: str, method: str, weight_max: float,
                 prior: np.ndarray | None = None, strength: float = 0.0,
                 site_weight: np.ndarray | None = None) -> np.ndarray:
    """(F, S') the weights of the active shapes that make the offsets (F, M, 3) of the sites ``members``, from
    the samples in ``use_samples`` (F, M); with ``prior`` (F, S'), drawn towards it by ``strength``; each site's
    rows weighted by ``site_weight`` (M,) (weighted least squares: rows scaled by its square root)."""
    frames, columns = len(offsets), np.flatnonzero(active)
    out = np.zeros((frames, len(columns)))
    patterns, group = np.unique(use_samples[:, members], axis=0, return_inverse=True)
    group = np.asarray(group).reshape(-1)
    systems, chosen_frames = [], []
    for p, pattern in enumerate(patterns):
        use = members[pattern]
        chosen = np.flatnonzero(group == p)
        if not len(use):
            if prior is not None:
                out[chosen] = prior[chosen]
            continue
        matrix = _encode(rig.offsets[columns][:, use], channels).T                # (rows, S')
        targets = _encode(offsets[chosen][:, use], channels).T                     # (rows, f)
        if site_weight is not None:
            root = np.repeat(np.sqrt(site_weight[use]), len(matrix) // len(use))    # rows are site-major
            matrix, targets = matrix * root[:, None], targets * root[:, None]
        if prior is not None and strength > 0:
            energy = (matrix ** 2).sum(0)
            # a shape that does not move these markers keeps the whole face's weight
            scale = np.sqrt(strength * np.maximum(energy, 1e-3 * energy.mean() + 1e-300))
            matrix = np.vstack([matrix, np.diag(scale)])
            targets = np.vstack([targets, scale[:, None] * prior[chosen].T])
        systems.append((matrix, targets))
        chosen_frames.append(chosen)
    for chosen, solved in zip(chosen_frames, _solve_systems(systems, method, weight_max)):
        out[chosen] = solved.T
    return out


def _solve_regions(rig: SolveRig, local: np.ndarray, use_samples: np.ndarray, active: np.ndarray, channels: str,
                   method: str, weight_max: float, region_prior: float = 0.0,
                   site_weight: np.ndarray | None = None) -> np.ndarray:
    """(F, R, S) every region's weights from the samples in ``use_samples`` (F, M), each drawn towards the whole
    face's by ``region_prior`` (the module doc), each site's rows weighted by ``site_weight`` (M,)."""
    frames = len(local)
    offsets = np.where(use_samples[..., None], local - rig.rest[None], 0.0)
    weights = np.zeros((frames, len(rig.region_names), len(rig.shape_names)))
    if not active.any():
        return weights
    whole = None
    if region_prior > 0 and len(rig.region_names) > 1:
        whole = _solve_sites(rig, offsets, use_samples, np.arange(len(rig.site_names)), active, channels, method,
                             weight_max, site_weight=site_weight)
    for r in range(len(rig.region_names)):
        members = np.flatnonzero(rig.site_region == r)
        if not len(members):
            if whole is not None:
                weights[:, r][:, active] = whole
            continue
        weights[:, r][:, active] = _solve_sites(rig, offsets, use_samples, members, active, channels, method,
                                                weight_max, whole, region_prior, site_weight)
    return weights
