"""The Mitsuba 3 reference: brute-force subsurface scattering of the head (Part 4's ground truth).

The skin is a ``roughdielectric`` boundary (GGX, IOR 1.4) around a ``homogeneous`` medium of skin1 (Jensen et
al. 2001): ``sigma_t`` normalised to its largest channel with that maximum in ``scale`` (Mitsuba refuses an RGB
``sigma_t`` above 1) and ``albedo = sigma_s' / (sigma_s' + sigma_a)``, in the scene's units through
``mm_per_unit``. The albedo map modulates the boundary's ``specular_transmittance`` by its square root, applied on
entry and on exit, so a path through the skin picks the albedo up once. ``volpathmis`` with emitter sampling off
inside the medium: measured here against an independent Monte Carlo of a slab, ``volpath`` reads red 41% high
with this chromatic medium and emitter sampling in the medium reads 1-2% low; a smooth ``dielectric`` boundary
would never see a point light, hence the rough one.

To compare like with like, :func:`render_reference` also renders the boundary's reflection alone (the same
boundary over a black medium, the same seeds) and returns the image without it: the realtime side has no
specular term, so the diffuse light of both is what is compared.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from facerig_usd.render.mitsuba_setup import choose_variant
from facerig_usd.render.scene import (SKIN1_SIGMA_A, SKIN1_SIGMA_S_PRIME, SKIN_IOR, TEETH_ALBEDO, Camera,
                                      PointLight, RenderEye, RenderMesh, RenderTeeth, eye_albedo)

__all__ = ["ReferenceImage", "BOUNDARIES", "skin_medium", "render_reference", "render_specular", "slab_reflectance",
           "ROUGHNESS"]

ROUGHNESS = 0.3
"""GGX alpha of the skin's boundary (Weyrich et al. 2006 measure 0.3-0.45 across the face)."""


@dataclass
class ReferenceImage:
    """The reference: ``diffuse`` (the full image less the boundary's reflection), ``full``, ``specular`` and the
    coverage ``alpha``, all (H, W, 3) or (H, W) float32 linear; the variant and seconds it took."""

    diffuse: np.ndarray
    full: np.ndarray
    specular: np.ndarray
    alpha: np.ndarray
    variant: str
    seconds: float


def skin_medium(mm_per_unit: float, *, sigma_s_prime: np.ndarray = SKIN1_SIGMA_S_PRIME,
                sigma_a: np.ndarray = SKIN1_SIGMA_A, black: bool = False) -> dict:
    """The ``homogeneous`` medium of the skin in scene units (coefficients given per mm)."""
    sigma_t = (np.asarray(sigma_s_prime) + np.asarray(sigma_a)) * mm_per_unit
    scale = float(sigma_t.max())
    albedo = np.zeros(3) if black else np.asarray(sigma_s_prime) / (np.asarray(sigma_s_prime) + np.asarray(sigma_a))
    return {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": (sigma_t / scale).tolist()}, "scale": scale,
            "albedo": {"type": "rgb", "value": albedo.tolist()}, "sample_emitters": False}


def _mesh(mi, mesh: RenderMesh | RenderEye | RenderTeeth, bsdf, medium, name: str = "head"):
    """A Mitsuba mesh of the corners (one vertex per corner: the UVs may be face-varying)."""
    count = len(mesh.positions)
    props = mi.Properties()
    props["bsdf"] = bsdf
    if medium is not None:
        props["interior"] = medium
    shape = mi.Mesh(name, 3 * count, count, props, True, True)
    params = mi.traverse(shape)
    uv = mesh.uv.reshape(-1, 2).astype(np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]        # Mitsuba's bitmaps put v = 0 on the image's first row
    buffers = {"vertex_positions": mesh.positions.reshape(-1).astype(np.float32),
               "vertex_normals": mesh.normals.reshape(-1).astype(np.float32), "vertex_texcoords": uv.reshape(-1),
               "faces": np.arange(3 * count, dtype=np.uint32)}
    for key, values in buffers.items():       # each buffer's own array type: JIT arrays, or scalar ones
        params[key] = type(params[key])(values)
    params.update()
    return shape


def _sensor(mi, camera: Camera, spp: int) -> dict:
    distance = float(np.linalg.norm(np.subtract(camera.position, camera.target)))
    return {"type": "perspective", "fov": float(camera.fov_y), "fov_axis": "y",
            "near_clip": distance * 0.01, "far_clip": distance * 10.0,
            "to_world": mi.ScalarTransform4f().look_at(origin=list(camera.position), target=list(camera.target),
                                                       up=list(camera.up)),
            "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgba"},
            "sampler": {"type": "independent", "sample_count": spp}}


def _render(mi, scene_dict: dict, spp: int, seed: int, passes: int,
            progress: Callable[[float], None] | None) -> np.ndarray:
    scene = mi.load_dict(scene_dict)
    total = None
    for index in range(passes):
        image = np.array(mi.render(scene, seed=seed * 7919 + index, spp=spp), np.float64)
        total = image if total is None else total + image
        if progress:
            progress((index + 1) / passes)
    return (total / passes).astype(np.float32)


BOUNDARIES = ("index_matched", "rough", "lambert")
"""The reference's skin: skin1 behind an index-matched or a rough boundary, or (``lambert``) no medium at all, a
Lambertian surface of the albedo, which separates what occlusion does from what scattering does."""


def _lights(scene: dict, lights: list[PointLight], ambient=(0.0, 0.0, 0.0)) -> None:
    for index, light in enumerate(lights):
        scene[f"light{index}"] = {"type": "point", "position": list(map(float, light.position)),
                                  "intensity": {"type": "rgb", "value": list(map(float, light.intensity))}}
    if any(float(c) > 0 for c in ambient):
        scene["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": list(map(float, ambient))}}


def _props(mi, scene: dict, eyes: list[RenderEye], reflectance, teeth: RenderTeeth | None = None) -> None:
    """The eyeballs and the teeth as diffuse surfaces: ``reflectance`` "albedo" (the eye's lat-long albedo, the
    teeth's :data:`TEETH_ALBEDO`), or a constant."""
    if teeth is not None:
        value = list(map(float, TEETH_ALBEDO)) if reflectance == "albedo" else [float(reflectance)] * 3
        scene["teeth"] = _mesh(mi, teeth, mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb",
                                                                                            "value": value}}),
                               None, name="teeth")
    if reflectance == "albedo":
        texture = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(eye_albedo())), "raw": True,
                   "wrap_mode": "repeat"}
    else:
        texture = {"type": "rgb", "value": [float(reflectance)] * 3}
    for index, eye in enumerate(eyes):
        scene[f"eye{index}"] = _mesh(mi, eye, mi.load_dict({"type": "diffuse", "reflectance": texture}), None,
                                     name=f"eye{index}")


def render_reference(mesh: RenderMesh, albedo: np.ndarray, camera: Camera, lights: list[PointLight], *,
                     spp: int = 64, seed: int = 0, boundary: str = "index_matched", roughness: float = ROUGHNESS,
                     prefer_llvm: bool = True, eyes: list[RenderEye] | None = None, teeth: RenderTeeth | None = None,
                     ambient: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     progress: Callable[[str, float], None] | None = None) -> ReferenceImage:
    """Render the skin by brute-force subsurface scattering; ``albedo`` (H, W, 3) linear, row 0 at v = 1.

    ``boundary="index_matched"`` (default): a ``null`` boundary, emitter sampling at every scattering event in
    the medium, and the albedo map applied where the light leaves the skin (post-scatter, Mitsuba's own filtered
    albedo of the pixel), which is how the realtime shaders apply it. ``"rough"``: the ``roughdielectric``
    boundary with the albedo's square root on its transmission, and its reflection rendered alone and taken out.
    ``"lambert"``: no medium, a Lambertian surface of the albedo (``path``, every bounce): an opaque skin.
    Measured on the demo head at 64 spp: the rough boundary's pixels have 10x the noise (relative standard
    deviation 1.7-2.4 against 0.18-0.24; HISTORY.md), since a point light is then reached only by connections
    through the boundary from inside. All lights cast shadows here (the realtime side shadows only those marked
    ``shadowed``). ``eyes`` are diffuse surfaces with the eye's lat-long albedo; the skin's albedo is not put on
    them, and where the boundary's reflection is taken out they are black in that pass, so they keep their own
    light; ``teeth`` likewise, of :data:`TEETH_ALBEDO`. ``ambient``: a uniform environment of that radiance around the scene (a sky), as the realtime side's.
    With a sky the reference's alpha is 1 everywhere; the realtime coverage gives the masks."""
    import time

    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, not {boundary!r}")
    start = time.perf_counter()
    variant = choose_variant(prefer_llvm)
    import mitsuba as mi

    albedo = np.clip(np.asarray(albedo, np.float32)[..., :3], 0.0, 1.0)
    passes = max(1, min(8, spp // 16))
    per_pass = max(1, spp // passes)
    sensor = _sensor(mi, camera, per_pass)

    def report(key):
        return (lambda done: progress(key, done)) if progress else None

    if boundary == "lambert":
        texture = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(albedo)), "raw": True}
        scene = {"type": "scene", "integrator": {"type": "path", "max_depth": -1}, "sensor": sensor,
                 "head": _mesh(mi, mesh, mi.load_dict({"type": "diffuse", "reflectance": texture}), None)}
        _lights(scene, lights, ambient)
        _props(mi, scene, eyes or [], "albedo", teeth)
        light = _render(mi, scene, per_pass, seed, passes, report("lambert"))
        return ReferenceImage(light[..., :3], light[..., :3], np.zeros_like(light[..., :3]), light[..., 3], variant,
                              time.perf_counter() - start)
    if boundary == "index_matched":
        medium = skin_medium(mesh.mm_per_unit)
        medium["sample_emitters"] = True
        scene = {"type": "scene", "integrator": {"type": "volpathmis", "max_depth": -1}, "sensor": sensor,
                 "head": _mesh(mi, mesh, mi.load_dict({"type": "null"}), mi.load_dict(medium))}
        _lights(scene, lights, ambient)
        _props(mi, scene, eyes or [], "albedo", teeth)
        light = _render(mi, scene, per_pass, seed, passes, report("subsurface"))
        texture = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(albedo)), "raw": True}
        surface = mi.load_dict({"type": "diffuse", "reflectance": texture})
        aov = {"type": "scene", "integrator": {"type": "aov", "aovs": "albedo:albedo"},
               "sensor": _sensor(mi, camera, 16), "head": _mesh(mi, mesh, surface, None)}
        _props(mi, aov, eyes or [], 1.0, teeth)        # the eyes' light already holds their albedo
        pixel_albedo = np.array(mi.render(mi.load_dict(aov), seed=seed), np.float32)
        colour = pixel_albedo[..., -3:] / np.maximum(light[..., 3:4], 1e-6)     # filtered albedo over coverage
        diffuse = light[..., :3] * colour
        return ReferenceImage(diffuse, diffuse, np.zeros_like(diffuse), light[..., 3], variant,
                              time.perf_counter() - start)

    images = {}
    for key, black in (("full", False), ("specular", True)):
        scene = _rough_scene(mi, mesh, albedo, sensor, lights, ambient, roughness, black)
        _props(mi, scene, eyes or [], 0.0 if black else "albedo", teeth)
        images[key] = _render(mi, scene, per_pass, seed, passes, report(key))
    full, specular = images["full"], images["specular"]
    return ReferenceImage(np.maximum(full[..., :3] - specular[..., :3], 0.0), full[..., :3], specular[..., :3],
                          full[..., 3], variant, time.perf_counter() - start)


def _rough_scene(mi, mesh: RenderMesh, albedo: np.ndarray, sensor: dict, lights: list[PointLight], ambient,
                 roughness: float, black: bool) -> dict:
    """The skin behind the rough dielectric (GGX, IOR 1.4, the albedo's square root on its transmission) over
    skin1, or (``black``) over a medium that absorbs all it lets in: the boundary's reflection alone."""
    texture = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(np.sqrt(albedo))), "raw": True}
    bsdf = mi.load_dict({"type": "roughdielectric", "distribution": "ggx", "alpha": float(roughness),
                         "int_ior": SKIN_IOR, "ext_ior": 1.0, "specular_transmittance": texture})
    medium = mi.load_dict(skin_medium(mesh.mm_per_unit, black=black))
    scene = {"type": "scene", "integrator": {"type": "volpathmis", "max_depth": -1 if not black else 8},
             "sensor": sensor, "head": _mesh(mi, mesh, bsdf, medium)}
    _lights(scene, lights, ambient)
    return scene


def render_specular(mesh: RenderMesh, camera: Camera, lights: list[PointLight], *, spp: int = 64, seed: int = 0,
                    roughness: float = ROUGHNESS, prefer_llvm: bool = True,
                    eyes: list[RenderEye] | None = None, teeth: RenderTeeth | None = None) -> ReferenceImage:
    """The skin's specular reflection alone, every light shadowed: the rough boundary (GGX of alpha
    ``roughness``, IOR 1.4) over a medium that absorbs all it lets in (the reflection pass of
    ``render_reference(boundary="rough")``), eyes and teeth black. Its image is in ``full`` and ``specular``."""
    import time

    start = time.perf_counter()
    variant = choose_variant(prefer_llvm)
    import mitsuba as mi

    passes = max(1, min(8, spp // 16))
    per_pass = max(1, spp // passes)
    scene = _rough_scene(mi, mesh, np.ones((2, 2, 3), np.float32), _sensor(mi, camera, per_pass), lights,
                         (0.0, 0.0, 0.0), roughness, black=True)
    _props(mi, scene, eyes or [], 0.0, teeth)
    image = _render(mi, scene, per_pass, seed, passes, None)
    return ReferenceImage(np.zeros_like(image[..., :3]), image[..., :3], image[..., :3], image[..., 3], variant,
                          time.perf_counter() - start)


_SLAB_CACHE: dict = {}


def slab_reflectance(*, boundary: str = "smooth", spp: int = 1024, size: int = 8, seed: int = 0,
                     prefer_llvm: bool = True) -> np.ndarray:
    """Diffuse reflectance of a 400 x 400 x 200 mm slab of skin1 under a uniform environment of radiance 1, seen
    head-on: behind a smooth dielectric of IOR 1.4 (``"smooth"``: (radiance - F0) / (1 - F0), the reference's own
    check against an independent Monte Carlo) or index-matched (``"index_matched"``: the radiance, the boundary
    the image diffs use, so the realtime side's albedo is scaled by what the reference's medium reflects)."""
    key = (boundary, spp, size, seed)
    if key in _SLAB_CACHE:
        return _SLAB_CACHE[key].copy()
    choose_variant(prefer_llvm)
    import mitsuba as mi

    T = mi.ScalarTransform4f
    medium = skin_medium(1.0)
    medium["sample_emitters"] = boundary == "index_matched"
    bsdf = {"type": "dielectric", "int_ior": SKIN_IOR, "ext_ior": 1.0} if boundary == "smooth" else {"type": "null"}
    scene = {"type": "scene", "integrator": {"type": "volpathmis", "max_depth": -1},
             "sensor": {"type": "orthographic",
                        "to_world": T().look_at(origin=[0, 0, 500], target=[0, 0, 0], up=[0, 1, 0]) @ T().scale(
                            [5, 5, 1]),
                        "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
                        "sampler": {"type": "independent", "sample_count": spp}},
             "environment": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
             "slab": {"type": "cube", "to_world": T().translate([0, 0, -100]) @ T().scale([200, 200, 100]),
                      "bsdf": bsdf, "interior": medium}}
    radiance = np.array(mi.render(mi.load_dict(scene), seed=seed), np.float64)[..., :3].mean((0, 1))
    if boundary == "smooth":
        f0 = ((SKIN_IOR - 1.0) / (SKIN_IOR + 1.0)) ** 2
        radiance = (radiance - f0) / (1.0 - f0)
    _SLAB_CACHE[key] = radiance
    return radiance.copy()
