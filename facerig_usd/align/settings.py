"""Every tunable number of the alignment in one place, recorded whole in the provenance of each layer it makes."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from facerig_usd.align.deform import Schedule

__all__ = ["AlignSettings", "DEFAULT_DOT_RADIUS_MM"]

DEFAULT_DOT_RADIUS_MM = 1.5
"""The painted dots' radius when the session manifest gives none."""


@dataclass(frozen=True)
class AlignSettings:
    """Parameters of :func:`facerig_usd.align.scan_align.align_scan`; lengths in stage units, spacings in
    marker spacings (the median distance of a marker site to its nearest other site)."""

    dot_radius: float = DEFAULT_DOT_RADIUS_MM
    """Radius of the painted dots."""
    min_locators: int = 12
    """A scan with fewer locators (or labels) is refused."""
    schedule: Schedule = field(default_factory=Schedule)
    """The SolveForLocators / LockToScan / RelaxMesh loop."""
    start_weight: float = 3.0
    """Weight of the locators in the smooth deformation the loop starts from."""
    still_fraction: float = 0.2
    """Rigid fit: a site within this many dot radii of where the skull's fit puts it counts as still."""
    free_dot_limit: float = 1.0
    """How near a free dot must be to a free site's predicted place to be assigned to it (spacings)."""
    surface_fit_limit: float = 0.1
    """A scan whose own pose is measured takes the pose of its surface on the rig when the kept surface lies
    within this many dot radii of the rig on average (the rig is the scan's shape)."""
    support_limit: float = 1.0
    """A label is refused when its site's displacement differs from its neighbours' by more (spacings)."""
    relabel_limit: float = 0.2
    """How near a site's place on the refined mesh its dot must be to label it (spacings)."""
    texture_passes: int = 2
    """Passes of the solve loop and the texture refinement: the second starts where the texture moved the skin,
    so the lock finds surface the first had none in reach of, and sites the first could not label get dots."""
    max_texture_passes: int = 4
    """More passes, up to this many, while each pass labels more sites (an open jaw's chin, labelled from the
    mouth outwards as the refined mesh reaches it)."""
    texture_texels: int = 1024
    """Size of the rig-UV textures the flow runs on."""
    eye_contact: float = 0.0
    """The skin within this distance of an eyeball on the neutral (the eyelids, which rest on the globe) keeps its
    distance from the eyeball's centre in every scan: the lids slide on the eyes
    (:class:`facerig_usd.align.deform.EyeContact`; a rig without eyes has none). Off by default: at 2 mm (chosen
    on the tuning seeds 3 and 4) most expressions' eyelids come out nearer the truth, but a browsUp's upper lid,
    which the brows' dots drag up along the globe, folds, and on two of the three held-out seeds that scan got
    worse (benchmarks/RESULTS.md)."""
    camera_flow: bool = True
    """After the texture passes, the flow between the neutral's and each expression's scan as one camera in
    front of the face sees them moves the skin where it slid farther than the rig-UV flow follows
    (:mod:`facerig_usd.align.views`)."""
    cameras_around: int = 0
    """Cameras round the front one (turned 35 degrees from it, evenly round), each seeing skin that the front
    camera sees edge-on (:func:`facerig_usd.align.views.view_directions`). None by default: on a tuning seed
    four more brought a browsUp and a frown nearer (face p95 1.17 -> 1.05, 0.94 -> 0.87 mm) but a jawOpen's
    p95 went 1.16 -> 1.21, and each camera costs as much again (benchmarks/HISTORY.md)."""
    camera_min_correction: float = 3.0
    """The camera moves a vertex only where it sees the skin over this many of its pixels from where the texture
    passes put it (nearer, the rig-UV flow is the more precise; benchmarks/HISTORY.md has the choice)."""
    camera_lid_band: float = 4.0
    """The skin within this distance of an eyeball's sphere on the neutral (the eyelids) may slide as a patch
    over the globe: there a camera target that disagrees with its neighbours' is kept when ``camera_lid_share``
    of its pixels' flow held (a browsUp's upper lid, dragged up by the brows' dots, slid millimetres farther
    than the skin round it). Only there: kept everywhere, wrong targets on a smile's nose and forehead came
    through (benchmarks/HISTORY.md). Negative: off; so is a rig without eyes."""
    camera_lid_share: float = 0.9
    """See ``camera_lid_band``. The share of a vertex's pixels whose flow held separates the camera's right targets
    from its wrong ones (benchmarks/HISTORY.md has the figures and the choice)."""
    unseen_margin: float = 3.0
    """The skin the neutral's scan does not show (farther than the last lock distance from it: the lips' inner
    bands, shut in the neutral; the canthi), and this far around it, is re-solved as rigidly as possible after
    the texture and the camera (:func:`facerig_usd.align.deform.as_rigid_as_possible`): no texture can say where
    it slid. Negative: off. Wider, more of the lids round the canthi turn with them: the browsUps and frowns gain
    and, past a few millimetres, the mouths lose (benchmarks/HISTORY.md has the choice)."""
    unseen_data_weight: float = 0.1
    """The pull of that skin to the scan's closest points against its rigidity (times each vertex's cotangent
    degree). Weak: a closest point says where the skin is across the scan, not along it, and pulled hard the
    skin slides there; held by its shape, it turns as the skin round it does. A smile's lips, which stretch
    rather than turn, want a stronger pull than the other expressions (benchmarks/HISTORY.md has the choice)."""
    rigid_radius: float = 0.75
    """Rigid re-fit: the skin within this many spacings of a rigid site."""
    flow_weight: float = 3.0
    """Weight of the flow's targets in the deformation (times each vertex's flow trust)."""
    flow_rounds: int = 2
    """Rounds of flow and re-projection per pass: more let the vertices with a valid flow drift."""
    flow_tolerance: float = 0.15
    """Stop the rounds once the median flow is under this many texels."""
    flow: str = "neutral"
    """Whom each expression's texture flows to: "neutral" (each to the neutral, while it is aligned) or
    "neighbours" (then, once every scan is aligned, the talk's three rounds of flow to each one's 5 nearest
    scans by curvature and the neutral, the per-vertex median: :mod:`facerig_usd.align.neighbours`)."""
    neighbour_rounds: int = 3
    """Rounds of the neighbour flow (the talk's three)."""
    neighbour_features: tuple[str, ...] = ("curvature", "diffuse")
    """What the neighbour flow runs on each round, in order: the talk's curvature then high-pass diffuse."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def with_dot_radius(self, dot_radius: float) -> AlignSettings:
        return dataclasses.replace(self, dot_radius=float(dot_radius))
