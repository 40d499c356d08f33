"""``facerig render ACTOR``: one frame of the actor through the Mitsuba reference and the realtime shaders, and
``facerig validate --render``: the image diffs between them.

Reads the aligned neutral (or, with ``--frame``, the rig at that time code as UsdSkel evaluates the skeleton's
bound animation: its blendshape weights through ``BlendShapeQuery``, in the head's frame), the neutral's maps
(diffuse and tangent-space normal; a layout in UDIM tiles is packed side by side into one atlas for both
renderers) and its per-vertex SH visibility; for a frame of a compressed actor whose take has texture weights,
the frame's diffuse and normal map as the compressed rig holds them (rebuilt in the shaders, and the diffuse by
the decoder for the reference). The camera and the four lights are read from ``/Actor/Render`` when
the stage has them (a ``UsdGeom.Camera`` and ``UsdLux.SphereLight`` prims with ``treatAsPoint``; a light's
W/sr are ``inputs:intensity`` times ``inputs:color``; ``UsdLux.ShadowAPI``'s ``inputs:shadow:enable`` marks the
realtime side's shadow-mapped light), otherwise made in front of the face and written, so that a DCC sees the
same scene. Writes ``renders/<frame>/reference.exr`` and ``realtime_<approximation>.exr`` (linear RGBA), and one
layer per rendered frame, ``layers/render/<frame>.usda``, recording what was rendered. Reference renders are
cached in ``renders/cache/`` under the hash of everything they depend on.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, UsdSkel, Vt

from facerig_usd.actor import (ALIGNED, MAPS, REGIONAL_SEPARATOR, RENDER, RENDER_FRAMES, RIG, RIG_MESH, SKELETON,
                               mm_per_unit, neutral_scan_name, read_aligned, read_map_tiles, read_rig, read_shapes, region_vertex_weights, scan_prims)
from facerig_usd.errors import FaceRigError
from facerig_usd.driven import drive, driver_of, read_driven_basis, read_vertex_basis, rebuild
from facerig_usd.eyes.occlusion import split_eyes
from facerig_usd.eyes.stage_tool import EYE_AO, read_eyes
from facerig_usd.teeth.occlusion import jaw_points
from facerig_usd.teeth.stage_tool import TEETH_AO, jaw_transforms, read_teeth
from facerig_usd.files import write_image
from facerig_usd.geometry.mesh import concatenate_meshes
from facerig_usd.progress import Progress, quiet
from facerig_usd.render.realtime import (APPROXIMATIONS, TESSELLATION, Approximation, PCAMap, approximation,
                                        render_realtime)
from facerig_usd.render.reference import BOUNDARIES, render_reference, slab_reflectance
from facerig_usd.render.scene import (Camera, PointLight, RenderEye, RenderMesh, RenderTeeth, digest, four_lights,
                                      frame_camera, render_eye, render_mesh, render_teeth)
from facerig_usd.pipeline import part_inputs
from facerig_usd.stage import open_actor, write_layer

__all__ = ["RENDER", "SKIN_MATERIAL", "MATERIAL", "RenderSettings", "render_actor", "compare_renders", "frame_name",
           "skin_shading"]

SKIN_MATERIAL = f"{RENDER}/SkinMaterial"
MATERIAL = "material"
"""The approximation the skin material's FaceRigSkinShadingAPI names: what the engine would ship."""
SHADING_MODES = {"geometryDetailBlend": "one_pass", "textureSpaceBlur": "texture_blur", "lambert": "lambert"}
LIGHT_NAMES = ("Key", "Fill", "Rim", "Under")
SKY = f"{RENDER}/Lights/Sky"


@dataclass(frozen=True)
class RenderSettings:
    """What to render: the frame (None: the neutral at rest), image size, samples per pixel and seed of the
    reference, its boundary, the realtime approximations and whether their unshadowed lights use SH-AO; whether to
    measure the reference's noise floor and to render the skin patch."""

    frame: float | None = None
    width: int = 256
    height: int = 256
    spp: int = 256
    """Samples per pixel of the reference (head and patch): at 256 the patch's noise floor (FLIP 0.071 at 256 x 256)
    sits below the approximations' spread there (0.081); at 64 it is 0.108 at 128 x 128, above it."""
    seed: int = 0
    boundary: str = "index_matched"
    approximations: tuple[str, ...] = tuple(APPROXIMATIONS) + (MATERIAL,)
    use_shao: bool = True
    tessellation: str = "adaptive"
    tessellation_level: int = 4
    reference: bool = True
    realtime: bool = True
    sky: tuple[float, float, float] | None = None   # a uniform environment's radiance; None: the stage's, if any
    noise_floor: bool = True
    """Render the reference again at the next seed: the FLIP between the two is its noise floor, below which no
    approximation's difference from it means anything."""
    patch: bool = True
    """Render the skin patch too (:mod:`facerig_usd.render.patch`), where the approximations separate."""
    patch_size: int = 256

    def __post_init__(self) -> None:
        if self.boundary not in BOUNDARIES:
            raise FaceRigError(f"boundary must be one of {', '.join(BOUNDARIES)}, not '{self.boundary}'")
        for name in self.approximations:
            if name != MATERIAL:
                approximation(name)
        if self.tessellation not in TESSELLATION:
            raise FaceRigError(f"tessellation must be one of {', '.join(TESSELLATION)}, not '{self.tessellation}'")
        if self.sky is not None and (len(self.sky) != 3 or not all(np.isfinite(c) and c >= 0 for c in self.sky)):
            raise FaceRigError(f"the sky's radiance must be three finite numbers of at least 0, not {self.sky}")


def frame_name(frame: float | None) -> str:
    """The folder and layer part of a frame: ``rest``, ``frame0012``, ``frame0012_5``."""
    if frame is None:
        return "rest"
    whole = int(np.floor(frame))
    fraction = frame - whole
    return f"frame{whole:04d}" + (f"_{str(round(fraction, 4))[2:]}" if fraction else "")


@dataclass
class _Scene:
    mesh: RenderMesh
    albedo: np.ndarray                 # what the reference uses (and the realtime side without ``pca``)
    normal_map: np.ndarray | None
    camera: Camera
    lights: list[PointLight]
    source: str
    pca: PCAMap | None = None          # the frame's diffuse from the compressed rig, for the shaders
    pca_mean: np.ndarray | None = None  # the albedo map the shaders add the components to
    pca_normal: PCAMap | None = None   # the same for the normal map
    pca_normal_mean: np.ndarray | None = None
    albedo_source: str = "maps"
    eyes: list[RenderEye] = field(default_factory=list)
    sky: tuple[float, float, float] = (0.0, 0.0, 0.0)   # the uniform environment's radiance (0: none)
    eye_ao_source: str = ""                 # where the eyes' AO came from ("" without eyes)
    teeth: RenderTeeth | None = None
    teeth_ao_source: str = ""               # where the teeth's AO came from ("" without teeth)


def _neutral(stage: Usd.Stage) -> str:
    prims = scan_prims(stage)
    name = neutral_scan_name(prims)
    if name is None:
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: no neutral scan under /Actor/Capture")
    return name


def _packed_maps(stage: Usd.Stage, actor_dir: Path, neutral: str, corner_uv: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The neutral's diffuse and normal maps, the tiles of a UDIM layout side by side, and the UVs into that."""
    prim = stage.GetPrimAtPath(f"{MAPS}/{neutral}")
    if not prim or not prim.GetAttribute("faceRig:maps:diffuse").Get():
        raise FaceRigError(f"{actor_dir}: no maps for the neutral scan '{neutral}' at {MAPS}/{neutral} "
                           "(run facerig maps)")
    tiles = list(prim.GetAttribute("faceRig:maps:tiles").Get() or [1001])
    images = {}
    for key in ("diffuse", "normal"):
        image = read_map_tiles(prim, key, tiles)
        if image is None:
            raise FaceRigError(f"{prim.GetPath()}: no faceRig:maps:{key} (run facerig maps again)")
        images[key] = image
    # the normal map stays as stored (0.5 n + 0.5): the shader decodes it
    uv = np.asarray(corner_uv, np.float64).copy()
    tile_of = (1001 + np.floor(uv[..., 0]).astype(int) + 10 * np.floor(uv[..., 1]).astype(int))
    triangle_tile = tile_of.min(axis=1)
    unknown = sorted(set(triangle_tile.tolist()) - set(tiles))
    if unknown:
        raise FaceRigError(f"{RIG_MESH}: UVs in tile(s) {unknown} that the maps at {prim.GetPath()} do not have "
                           f"(they have {tiles})")
    column = np.searchsorted(np.asarray(tiles), triangle_tile)
    local = uv - np.floor(uv.min(axis=1, keepdims=True))
    uv[..., 0] = (column[:, None] + np.clip(local[..., 0], 0.0, 1.0)) / len(tiles)
    uv[..., 1] = np.clip(local[..., 1], 0.0, 1.0)
    return images["diffuse"], images["normal"], uv


def _frame_points(stage: Usd.Stage, rest: np.ndarray, frame: float) -> tuple[np.ndarray, str, dict[str, float]]:
    """The rig mesh at ``frame`` (the skeleton's bound animation's blendshape weights through BlendShapeQuery),
    the animation's path and the weight of each of the mesh's blendshapes by name."""
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    source = UsdSkel.BindingAPI(skeleton.GetPrim()).GetAnimationSourceRel().GetTargets() if skeleton else []
    if not source:
        raise FaceRigError(f"{stage.GetRootLayer().identifier}: no animation bound to {SKELETON} for frame "
                           f"{frame:g} (run facerig solve)")
    animation = UsdSkel.Animation(stage.GetPrimAtPath(source[0]))
    samples = animation.GetBlendShapeWeightsAttr().GetTimeSamples() if animation else []
    if not samples:
        raise FaceRigError(f"{source[0]}: no blendShapeWeights to render frame {frame:g} from")
    if not samples[0] <= frame <= samples[-1]:
        raise FaceRigError(f"frame {frame:g} is outside the take at {source[0]} (frames {samples[0]:g}-"
                           f"{samples[-1]:g})")
    mesh = stage.GetPrimAtPath(RIG_MESH)
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath(RIG)), Usd.PrimDefaultPredicate)
    skinning = cache.GetSkinningQuery(mesh)
    query = cache.GetSkelQuery(skeleton).GetAnimQuery()
    weights = skinning.GetBlendShapeMapper().Remap(query.ComputeBlendShapeWeights(frame))
    blend = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh))
    points = Vt.Vec3fArray.FromNumpy(np.asarray(rest, np.float32))
    sub_weights, shape_index, sub_index = blend.ComputeSubShapeWeights(weights)
    blend.ComputeDeformedPoints(sub_weights, shape_index, sub_index, blend.ComputeBlendShapePointIndices(),
                                blend.ComputeSubShapePointOffsets(), points)
    names = [str(n) for n in UsdSkel.BindingAPI(mesh).GetBlendShapesAttr().Get() or []]
    return np.asarray(points, np.float64), str(source[0]), dict(zip(names, map(float, weights)))


def _read_camera(stage: Usd.Stage) -> Camera | None:
    prim = stage.GetPrimAtPath(f"{RENDER}/Camera")
    if not prim or not prim.IsA(UsdGeom.Camera):
        return None
    camera = UsdGeom.Camera(prim)
    gf = camera.GetCamera(Usd.TimeCode.Default())
    matrix = np.asarray(gf.transform, np.float64).T          # Gf matrices are row-vector: transpose
    position = matrix[:3, 3]
    forward = -matrix[:3, 2]
    up = matrix[:3, 1]
    distance = float(prim.GetAttribute("faceRig:render:targetDistance").Get() or 1.0)
    size = prim.GetAttribute("faceRig:render:resolution").Get() or Gf.Vec2i(256, 256)
    fov = float(gf.GetFieldOfView(Gf.Camera.FOVVertical))
    return Camera(tuple(position), tuple(position + forward * distance), tuple(up), fov, int(size[0]), int(size[1]))


def _read_lights(stage: Usd.Stage) -> list[PointLight] | None:
    lights = []
    for name in LIGHT_NAMES:
        prim = stage.GetPrimAtPath(f"{RENDER}/Lights/{name}")
        if not prim:
            continue
        light = UsdLux.SphereLight(prim)
        matrix = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
        colour = np.asarray(light.GetColorAttr().Get() or (1, 1, 1), np.float64)
        intensity = float(light.GetIntensityAttr().Get() or 0.0)
        shadowed = bool(UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get()) if prim.HasAPI(UsdLux.ShadowAPI) \
            else False
        lights.append(PointLight(tuple(matrix[:3, 3]), tuple(colour * intensity), shadowed))
    return lights or None


def _read_sky(stage: Usd.Stage) -> tuple[float, float, float] | None:
    """The radiance of ``/Actor/Render/Lights/Sky`` (a UsdLux.DomeLight without a texture: color x intensity)."""
    prim = stage.GetPrimAtPath(SKY)
    if not prim:
        return None
    if not prim.IsA(UsdLux.DomeLight):
        raise FaceRigError(f"{SKY}: the sky must be a UsdLux.DomeLight, not a {prim.GetTypeName() or 'typeless prim'}")
    light = UsdLux.DomeLight(prim)
    if light.GetTextureFileAttr().Get():
        raise FaceRigError(f"{SKY}: a textured dome is not drawn yet; the sky is a uniform colour")
    colour = np.asarray(light.GetColorAttr().Get() or (1, 1, 1), np.float64)
    return tuple(float(c) for c in colour * float(light.GetIntensityAttr().Get() or 0.0))


def _author_camera_and_lights(out: Usd.Stage, camera: Camera, lights: list[PointLight],
                              sky: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    UsdGeom.Scope.Define(out, RENDER)
    usd_camera = UsdGeom.Camera.Define(out, f"{RENDER}/Camera")
    view = camera.view()
    to_world = np.linalg.inv(view)
    usd_camera.MakeMatrixXform().Set(Gf.Matrix4d(to_world.T.tolist()))
    aperture = 24.0
    usd_camera.CreateVerticalApertureAttr(aperture)
    usd_camera.CreateHorizontalApertureAttr(aperture * camera.width / camera.height)
    usd_camera.CreateFocalLengthAttr(aperture / (2.0 * np.tan(np.radians(camera.fov_y) / 2.0)))
    distance = float(np.linalg.norm(np.subtract(camera.target, camera.position)))
    usd_camera.CreateClippingRangeAttr(Gf.Vec2f(distance * 0.01, distance * 10.0))
    prim = usd_camera.GetPrim()
    prim.CreateAttribute("faceRig:render:targetDistance", Sdf.ValueTypeNames.Double).Set(distance)
    prim.CreateAttribute("faceRig:render:resolution", Sdf.ValueTypeNames.Int2).Set(Gf.Vec2i(camera.width,
                                                                                           camera.height))
    UsdGeom.Scope.Define(out, f"{RENDER}/Lights")
    for name, light in zip(LIGHT_NAMES, lights):
        usd_light = UsdLux.SphereLight.Define(out, f"{RENDER}/Lights/{name}")
        usd_light.CreateTreatAsPointAttr(True)
        usd_light.CreateRadiusAttr(0.0)
        intensity = np.asarray(light.intensity, np.float64)
        peak = float(intensity.max())
        usd_light.CreateIntensityAttr(peak)
        usd_light.CreateColorAttr(Gf.Vec3f(*(intensity / peak if peak > 0 else np.ones(3))))
        usd_light.AddTranslateOp().Set(Gf.Vec3d(*map(float, light.position)))
        shadow = UsdLux.ShadowAPI.Apply(usd_light.GetPrim())
        shadow.CreateShadowEnableAttr(bool(light.shadowed))
    if max(sky) > 0:
        dome = UsdLux.DomeLight.Define(out, SKY)
        peak = float(max(sky))
        dome.CreateIntensityAttr(peak)
        dome.CreateColorAttr(Gf.Vec3f(*(np.asarray(sky, np.float64) / peak)))


def _scene(stage: Usd.Stage, actor_dir: Path, settings: RenderSettings) -> _Scene:
    rig = read_rig(stage)
    if rig.corner_uv is None:
        raise FaceRigError(f"{RIG_MESH}: the rig mesh has no UVs (primvars:st); the renderers need them")
    aligned = read_aligned(stage)
    neutral = _neutral(stage)
    if neutral not in aligned:
        raise FaceRigError(f"{actor_dir}: the neutral scan '{neutral}' is not aligned (run facerig align)")
    # the rig's neutral as its blendshapes define it (an edit of the neutral moves it; the aligned scan does not)
    rest = read_shapes(stage)[0]
    albedo, normal_map, uv = _packed_maps(stage, actor_dir, neutral, rig.corner_uv)
    shao_primvar = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(f"{ALIGNED}/{neutral}")).GetPrimvar("faceRig:shao")
    shao = np.asarray(shao_primvar.Get(), np.float64).reshape(-1, 9) if shao_primvar and shao_primvar.HasValue() \
        else None
    if shao is not None and len(shao) != len(rest):
        shao = None
    points, source, shape_weights = (rest, RIG_MESH, {}) if settings.frame is None else \
        _frame_points(stage, rest, settings.frame)
    mesh = render_mesh(points, rig.triangles, uv, shao=shao, mm_per_unit=mm_per_unit(stage))
    face = rest[rig.sites] if len(rig.sites) else rest
    camera, lights = _read_camera(stage), _read_lights(stage)
    if camera is None or lights is None:
        # made here, then read back as the stage will store them, so a later run keys the same cached render
        scratch = Usd.Stage.CreateInMemory()
        _author_camera_and_lights(scratch, camera or frame_camera(face, size=(settings.width, settings.height),
                                                                  margin=1.05), lights or four_lights(face))
        camera, lights = _read_camera(scratch), _read_lights(scratch)
    if (camera.width, camera.height) != (settings.width, settings.height):
        camera = Camera(camera.position, camera.target, camera.up, camera.fov_y, settings.width, settings.height)
    scene = _Scene(mesh, albedo, normal_map, camera, lights, source)
    sky = settings.sky if settings.sky is not None else _read_sky(stage)
    scene.sky = tuple(float(c) for c in (sky or (0.0, 0.0, 0.0)))
    if settings.frame is not None:
        _frame_maps(stage, scene, neutral, source, settings.frame)
    _frame_eyes(stage, scene, settings.frame)
    _frame_teeth(stage, scene, settings.frame, shape_weights, rest, sorted(aligned))
    return scene


def _frame_teeth(stage: Usd.Stage, scene: _Scene, frame: float | None, shape_weights: dict[str, float],
                 rest: np.ndarray, shapes: list[str]) -> None:
    """The rig's teeth at the frame: the lower row moved by the shapes' jaws blended by the frame's weights
    (:func:`jaw_weights`), with the teeth basis's AO (its mean for the neutral, else driven by the frame's
    joints)."""
    rows = read_teeth(stage)
    if not rows:
        return
    lower = [r for r in rows if r.row == "lower"]
    placed = {r.path: r.points for r in rows}
    if frame is not None and lower:
        jaws, _ = jaw_transforms(stage, shapes)
        weights = jaw_weights(stage, shapes, shape_weights, np.concatenate([r.points for r in lower]), rest)
        for r in lower:
            placed[r.path] = jaw_points(r.points, jaws, weights)
    basis_prim = stage.GetPrimAtPath(TEETH_AO)
    ao = None
    if not basis_prim:
        scene.teeth_ao_source = "none (run facerig teeth)"
    else:
        targets = [str(t) for t in basis_prim.GetRelationship("vertexMeshes").GetTargets()]
        if targets != [r.path for r in rows]:
            raise FaceRigError(f"{TEETH_AO}: its vertexMeshes {targets} are not the rig's teeth "
                               f"{[r.path for r in rows]} (rerun facerig teeth)")
        mean, components = read_vertex_basis(basis_prim)
        weights = np.zeros(len(components))
        scene.teeth_ao_source = f"{TEETH_AO} mean (the neutral)"
        if frame is not None:
            drivers, matrix = driver_of(basis_prim, len(components))
            weights = drive(matrix, _joint_heights(stage, scene.source, drivers, frame, "teeth's"))
            scene.teeth_ao_source = f"{TEETH_AO} driven by {len(drivers)} joints at frame {frame:g}"
        ao = rebuild(mean, components, weights)
        if len(ao) != sum(len(r.points) for r in rows):
            raise FaceRigError(f"{TEETH_AO}: {len(ao)} values for the teeth's {sum(len(r.points) for r in rows)} "
                               "vertices (rerun facerig teeth)")
    scene.teeth = render_teeth(*concatenate_meshes([(placed[r.path], r.triangles) for r in rows]), ao)


JAW_NEIGHBOURS = 64
"""How many rig vertices nearest the lower teeth decide whose regional weights the jaw follows."""


def jaw_weights(stage: Usd.Stage, shapes: list[str], shape_weights: dict[str, float], lower_teeth: np.ndarray,
                rest: np.ndarray) -> np.ndarray:
    """(S,) how far the frame moves each shape's jaw: the shape's own weight, plus its regional weights
    (``<shape>__<region>``, the solve's) averaged by the region weights of the rig vertices nearest the lower
    teeth (the chin's regions decide the jaw)."""
    from scipy.spatial import cKDTree

    out = np.array([shape_weights.get(name, 0.0) for name in shapes])
    regional = any(REGIONAL_SEPARATOR in name for name in shape_weights)
    if regional:
        regions, vertex_weights = region_vertex_weights(stage, len(rest))
        distance, _ = cKDTree(lower_teeth).query(rest)
        near = np.argsort(distance, kind="stable")[:JAW_NEIGHBOURS]
        share = vertex_weights[near].mean(0)
        share = share / max(share.sum(), 1e-12)
        for s, name in enumerate(shapes):
            out[s] += sum(share[r] * shape_weights.get(f"{name}{REGIONAL_SEPARATOR}{region}", 0.0)
                          for r, region in enumerate(regions))
    return out


def _frame_eyes(stage: Usd.Stage, scene: _Scene, frame: float | None) -> None:
    """The rig's eyeballs with their AO at the frame: the eyes basis's mean for the neutral, else its weights
    driven by the frame's joints (FaceRigPCABasis ``driverMatrix`` on the Y offsets of ``driverJoints``)."""
    eyes = read_eyes(stage)
    if not eyes:
        return
    basis_prim = stage.GetPrimAtPath(EYE_AO)
    maps = None
    if not basis_prim:
        scene.eye_ao_source = "none (run facerig eyes)"
    else:
        maps, scene.eye_ao_source = _driven_map(stage, basis_prim, scene.source, frame, "eyes'")
        maps = split_eyes(maps, len(eyes))
    scene.eyes = [render_eye(eye.points, eye.triangles, eye.centre, eye.radius, None if maps is None else maps[e])
                  for e, eye in enumerate(eyes)]


def _driven_map(stage: Usd.Stage, basis_prim: Usd.Prim, animation: str, frame: float | None, what: str
                ) -> tuple[np.ndarray, str]:
    """A joint-driven basis's map at the frame (its mean, the neutral's, without one) and where it came from."""
    mean, components = read_driven_basis(basis_prim)
    if frame is None:
        return rebuild(mean, components, np.zeros(len(components))), f"{basis_prim.GetPath()} mean (the neutral)"
    drivers, matrix = driver_of(basis_prim, len(components))
    weights = drive(matrix, _joint_heights(stage, animation, drivers, frame, what))
    return (rebuild(mean, components, weights),
            f"{basis_prim.GetPath()} driven by {len(drivers)} joints at frame {frame:g}")


def _joint_heights(stage: Usd.Stage, animation: str, joints: list[str], frame: float, what: str) -> np.ndarray:
    """(J,) the Y of ``joints`` at ``frame`` in the animation, less their rest Y (the skeleton's rest pose)."""
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    names = [str(j) for j in skeleton.GetJointsAttr().Get()]
    rest = {n: np.asarray(m.ExtractTranslation()) for n, m in zip(names, skeleton.GetRestTransformsAttr().Get())}
    anim = UsdSkel.Animation(stage.GetPrimAtPath(animation))
    animated = [str(j) for j in anim.GetJointsAttr().Get()]
    translations = np.asarray(anim.GetTranslationsAttr().Get(frame), np.float64)
    missing = [j for j in joints if j not in animated or j not in rest]
    if missing:
        raise FaceRigError(f"{animation}: joint '{missing[0]}', which drives the {what} AO, is not animated")
    return np.array([translations[animated.index(j), 1] - rest[j][1] for j in joints])


def _frame_maps(stage: Usd.Stage, scene: _Scene, neutral: str, animation: str, frame: float) -> None:
    """The frame's diffuse and normal map from the compressed rig, when the take has texture weights: the
    shaders rebuild them from the components (``scene.pca``, ``scene.pca_normal``), the reference gets the same
    diffuse rebuilt on the CPU (it has no normal map: its geometry is the mesh)."""
    from facerig_usd.compress.decode import load_basis

    tiles = stage.GetPrimAtPath(f"{MAPS}/{neutral}").GetAttribute("faceRig:maps:tiles").Get() or [1001]
    for channel in ("Diffuse", "Normal"):
        weights_prim = stage.GetPrimAtPath(Sdf.Path(animation).GetParentPath().AppendChild(channel))
        if not weights_prim or weights_prim.GetTypeName() != "FaceRigTextureWeights":
            continue
        if len(tiles) > 1:      # the basis's window is in tile 1001's square, the shaders' UVs in the packed atlas
            scene.albedo_source = (f"the neutral's maps (the PCA maps of a layout in {len(tiles)} UDIM tiles are "
                                   "not rebuilt yet)")
            return
        targets = weights_prim.GetRelationship("basis").GetTargets()
        basis_prim = stage.GetPrimAtPath(targets[0]) if targets else None
        if not basis_prim:
            raise FaceRigError(f"{weights_prim.GetPath()}: its basis relationship names no FaceRigPCABasis")
        loaded = load_basis(basis_prim)
        count, regions, size = len(loaded.basis), len(loaded.masks), loaded.size
        values = np.asarray(weights_prim.GetAttribute("weights").Get(frame) or [], np.float64)
        if len(values) != 3 * regions * count:
            raise FaceRigError(f"{weights_prim.GetPath()}: {len(values)} weights at frame {frame:g}, not the "
                               f"3 x {regions} x {count} of {basis_prim.GetPath()}")
        weights = values.reshape(3, regions, count)
        pca = PCAMap(loaded.basis.reshape(count, size, size), loaded.masks.reshape(regions, size, size),
                     loaded.window, weights)
        if channel == "Diffuse":
            scene.pca, scene.pca_mean = pca, loaded.mean_full
            scene.albedo = loaded.full_map_of(weights)
            scene.albedo_source = str(weights_prim.GetPath())
        else:
            scene.pca_normal, scene.pca_normal_mean = pca, loaded.mean_full


def render_actor(actor_dir: Path | str, settings: RenderSettings | None = None, *,
                 progress: Progress | None = None) -> dict:
    """Render one frame of the actor by the reference and/or the realtime approximations; returns what was
    rendered (files, seconds, milliseconds) as a dict, also recorded in ``layers/render/<frame>.usda``."""
    import mitsuba

    settings = settings or RenderSettings()
    progress = progress or quiet()
    actor_dir = Path(actor_dir).resolve()
    stage = open_actor(actor_dir, load_payloads=False)   # the scans are not drawn: their geometry stays unloaded
    scene = _scene(stage, actor_dir, settings)
    name = frame_name(settings.frame)
    folder = actor_dir / "renders" / name
    folder.mkdir(parents=True, exist_ok=True)
    result: dict = {"frame": settings.frame, "name": name, "source": scene.source, "albedo": scene.albedo_source,
                    "eyes": len(scene.eyes), "eye_ao": scene.eye_ao_source, "sky": list(scene.sky),
                    "teeth": scene.teeth is not None, "teeth_ao": scene.teeth_ao_source,
                    "settings": asdict(settings),
                    "triangles": scene.mesh.triangle_count, "files": {}, "realtime_ms": {}}
    if settings.reference:
        _references(actor_dir, name, settings, progress, result, (
            scene.mesh.positions, scene.mesh.uv, scene.albedo, repr(scene.camera), repr(scene.lights), settings.spp,
            settings.boundary, mitsuba.__version__, repr(scene.sky), *[eye.positions for eye in scene.eyes],
            *([] if scene.teeth is None else [scene.teeth.positions])),
            f"{scene.camera.width}x{scene.camera.height}",
            lambda seed, on_step: render_reference(
                scene.mesh, scene.albedo, scene.camera, scene.lights, spp=settings.spp, seed=seed,
                boundary=settings.boundary, eyes=scene.eyes, teeth=scene.teeth, ambient=scene.sky, progress=on_step))
    if settings.realtime:
        # what the reference's skin reflects of the albedo map: its medium's, or all of it for a Lambertian skin
        reflectance = np.ones(3) if settings.boundary == "lambert" else slab_reflectance(boundary=settings.boundary)
        progress.item("realtime", len(settings.approximations), name)
        for method_name in settings.approximations:
            method = skin_shading(stage) if method_name == MATERIAL else approximation(method_name)
            if method_name == MATERIAL:
                result["material"] = {"mode": method.mode, "color_ratio": list(method.color_ratio),
                                      "lightmap_size": method.lightmap_size}
            draw = dict(normal_map=scene.normal_map if scene.pca_normal is None else scene.pca_normal_mean,
                        use_shao=settings.use_shao, reflectance=reflectance, tessellation=settings.tessellation,
                        max_level=settings.tessellation_level, pca=scene.pca, pca_normal=scene.pca_normal,
                        eyes=scene.eyes, teeth=scene.teeth, ambient=scene.sky)
            albedo = scene.albedo if scene.pca is None else scene.pca_mean
            render_realtime(scene.mesh, albedo, scene.camera, scene.lights, method, **draw)  # warm-up
            image = render_realtime(scene.mesh, albedo, scene.camera, scene.lights, method, **draw)
            _write_realtime(folder, method_name, image)
            result["files"][method_name] = f"renders/{name}/realtime_{method_name}.exr"
            result["realtime_ms"][method_name] = image.milliseconds
            result["realtime_triangles"] = image.triangles
            progress.step("realtime", f"{method_name} {image.milliseconds:.0f} ms")
            baked = any(eye.ao is not None for eye in scene.eyes) or (scene.teeth is not None
                                                                      and scene.teeth.ao is not None)
            if method_name == settings.approximations[0] and baked:
                # the talk's "Eyes: Big thing: AO" and "Teeth: Big thing: AO": the same image with the eyes' and
                # the teeth's AO off, to compare them with and without it
                without = f"{method_name}{NO_AO}"
                _write_realtime(folder, without, render_realtime(scene.mesh, albedo, scene.camera, scene.lights,
                                                                 method, use_eye_ao=False, use_teeth_ao=False,
                                                                 **draw))
                result["files"][without] = f"renders/{name}/realtime_{without}.exr"
        progress.finish("realtime", ", ".join(settings.approximations))
    _keep_earlier_images(stage, actor_dir, name, result)
    _write_render_layer(actor_dir, scene, name, settings, result)
    if settings.patch:
        result["patch"] = _render_patch(actor_dir, stage, settings, progress)
    return result


def _references(actor_dir: Path, name: str, settings: RenderSettings, progress: Progress, result: dict,
                key_parts: tuple, size: str, render: Callable) -> None:
    """The reference of ``renders/<name>/`` at the settings' seed, and with the noise floor at the next seed too
    (``reference_noise.exr``): each from the actor's render cache by the digest of ``key_parts`` and its seed, or
    rendered by ``render(seed, on_step)`` and cached. What the first records goes into ``result``."""
    folder = actor_dir / "renders" / name
    for seed in (settings.seed, settings.seed + 1) if settings.noise_floor else (settings.seed,):
        label = "reference" if seed == settings.seed else "reference_noise"
        cached = actor_dir / "renders" / "cache" / f"{digest(*key_parts, seed)[:32]}.exr"
        if cached.exists():
            rgba, info = _read_rgba(cached), {"reference_seconds": 0.0, "reference_cached": True}
        else:
            passes = max(1, min(8, settings.spp // 16)) * (2 if settings.boundary == "rough" else 1)
            progress.item(label, passes, f"{name}: {settings.spp} spp, seed {seed}, {size}")
            image = render(seed, lambda step, done: progress.step(label, f"{step} {done:.0%}"))
            progress.finish(label, f"{image.variant}, {image.seconds:.1f} s")
            info = {"reference_seconds": image.seconds, "reference_cached": False, "variant": image.variant}
            if image.variant == "scalar_rgb":
                info["variant_note"] = ("libLLVM was not found, so the reference rendered with mitsuba's "
                                        "scalar_rgb variant (slower): install Debian's libllvm19 or set "
                                        "DRJIT_LIBLLVM_PATH for llvm_ad_rgb")
                progress.note(info["variant_note"])
            rgba = np.dstack([image.diffuse, image.alpha])
            write_image(cached, rgba, channel_names=["R", "G", "B", "A"])
        if seed == settings.seed:
            result.update(info)
        write_image(folder / f"{label}.exr", rgba, channel_names=["R", "G", "B", "A"])
        result["files"][label] = f"renders/{name}/{label}.exr"


PATCH = "patch"
"""The render part and folder of the skin patch (:mod:`facerig_usd.render.patch`)."""


def _render_patch(actor_dir: Path, stage: Usd.Stage, settings: RenderSettings, progress: Progress) -> dict:
    """The skin patch, where the approximations separate (on a head with nearly flat normal maps they agree to
    1%): the reference at the settings' samples and both seeds, every approximation, and its render part."""
    import mitsuba

    from facerig_usd.render.patch import skin_patch

    patch = skin_patch(size=settings.patch_size)
    folder = actor_dir / "renders" / PATCH
    folder.mkdir(parents=True, exist_ok=True)
    result: dict = {"name": PATCH, "source": "skin patch (facerig_usd.render.patch)", "files": {}, "realtime_ms": {},
                    "triangles": patch.realtime_mesh.triangle_count}
    if settings.reference:
        _references(actor_dir, PATCH, settings, progress, result, (
            patch.reference_mesh.positions, patch.albedo, repr(patch.camera), repr(patch.lights), settings.spp,
            settings.boundary, mitsuba.__version__, "patch"), f"{settings.patch_size}x{settings.patch_size}",
            lambda seed, on_step: render_reference(
                patch.reference_mesh, patch.albedo, patch.camera, patch.lights, spp=settings.spp, seed=seed,
                boundary=settings.boundary, progress=on_step))
    if settings.realtime:
        reflectance = np.ones(3) if settings.boundary == "lambert" else slab_reflectance(boundary=settings.boundary)
        for method_name in settings.approximations:
            method = skin_shading(stage) if method_name == MATERIAL else approximation(method_name)
            draw = dict(normal_map=patch.normal_map, reflectance=reflectance)
            render_realtime(patch.realtime_mesh, patch.albedo, patch.camera, patch.lights, method, **draw)
            image = render_realtime(patch.realtime_mesh, patch.albedo, patch.camera, patch.lights, method, **draw)
            _write_realtime(folder, method_name, image)
            result["files"][method_name] = f"renders/{PATCH}/realtime_{method_name}.exr"
            result["realtime_ms"][method_name] = image.milliseconds
    _keep_earlier_images(stage, actor_dir, PATCH, result)
    parameters = {"settings": json.loads(json.dumps(asdict(settings)))}
    with write_layer(actor_dir, "render", part=PATCH, parameters=parameters,
                     inputs=part_inputs(actor_dir, "render", PATCH)) as out:
        UsdGeom.Scope.Define(out, f"{RENDER_FRAMES}")
        prim = UsdGeom.Scope.Define(out, f"{RENDER_FRAMES}/{PATCH}").GetPrim()
        prim.CreateAttribute("faceRig:render:source", Sdf.ValueTypeNames.String).Set(result["source"])
        prim.CreateAttribute("faceRig:render:samplesPerPixel", Sdf.ValueTypeNames.Int).Set(settings.spp)
        prim.CreateAttribute("faceRig:render:seed", Sdf.ValueTypeNames.Int).Set(settings.seed)
        prim.CreateAttribute("faceRig:render:boundary", Sdf.ValueTypeNames.Token).Set(settings.boundary)
        _author_images(prim, result)
    return result


def _author_images(prim: Usd.Prim, result: dict) -> None:
    for key, relative in result["files"].items():
        attribute = {"reference": "reference", "reference_noise": "referenceNoise"}.get(key, f"realtime:{key}")
        prim.CreateAttribute(f"faceRig:render:{attribute}", Sdf.ValueTypeNames.Asset).Set(
            Sdf.AssetPath(f"../../{relative}"))
    if "reference_seconds" in result:
        prim.CreateAttribute("faceRig:render:referenceSeconds", Sdf.ValueTypeNames.Double).Set(
            float(result["reference_seconds"]))


def _keep_earlier_images(stage: Usd.Stage, actor_dir: Path, name: str, result: dict) -> None:
    """A run of only --reference or only --realtime keeps the record of the other's images, where they are."""
    prim = stage.GetPrimAtPath(f"{RENDER_FRAMES}/{name}")
    if not prim:
        return
    for attribute in prim.GetAttributes():
        key = attribute.GetName()
        if key in ("faceRig:render:reference", "faceRig:render:referenceNoise"):
            method = "reference" if key.endswith("reference") else "reference_noise"
        elif key.startswith("faceRig:render:realtime:"):
            method = key.rsplit(":", 1)[1]
        else:
            continue
        relative = f"renders/{name}/" + (f"{method}.exr" if method.startswith("reference") else
                                         f"realtime_{method}.exr")
        if method not in result["files"] and (actor_dir / relative).exists():
            result["files"][method] = relative


def skin_shading(stage: Usd.Stage) -> Approximation:
    """The approximation ``/Actor/Render/SkinMaterial``'s FaceRigSkinShadingAPI names, as composed (a stronger
    layer's edits win; the schema's fallbacks, the talk's, where nothing is authored)."""
    prim = stage.GetPrimAtPath(SKIN_MATERIAL)
    scratch = Usd.Stage.CreateInMemory()      # held: a prim of a stage that is gone expires
    if not prim or not prim.HasAPI("FaceRigSkinShadingAPI"):
        prim = scratch.DefinePrim("/SkinMaterial", "Material")
        prim.ApplyAPI("FaceRigSkinShadingAPI")
    token = prim.GetAttribute("faceRig:skin:sssApproximation").Get()
    if token not in SHADING_MODES:
        raise FaceRigError(f"{prim.GetPath()}: faceRig:skin:sssApproximation is '{token}', not one of "
                           f"{', '.join(SHADING_MODES)}")
    order = int(prim.GetAttribute("faceRig:skin:shaoOrder").Get())
    if order != 2:
        raise FaceRigError(f"{prim.GetPath()}: faceRig:skin:shaoOrder is {order}; the shaders evaluate SH-AO of "
                           "order 2 (nine coefficients per vertex, what the maps stage bakes)")
    size = int(prim.GetAttribute("faceRig:skin:blurMapSize").Get())
    if size < 8:
        raise FaceRigError(f"{prim.GetPath()}: faceRig:skin:blurMapSize is {size}; at least 8 texels")
    ratio = tuple(float(c) for c in prim.GetAttribute("faceRig:skin:colorRatio").Get())
    return Approximation(MATERIAL, SHADING_MODES[token], ratio, size)


def _write_render_layer(actor_dir: Path, scene: _Scene, name: str, settings: RenderSettings, result: dict) -> None:
    parameters = {"settings": json.loads(json.dumps(asdict(settings)))}
    with write_layer(actor_dir, "render", part=name, parameters=parameters,
                     inputs=part_inputs(actor_dir, "render")) as out:
        _author_camera_and_lights(out, scene.camera, scene.lights, scene.sky)
        # the skin material the engine would ship: the schema's fallbacks (the talk's) unless a stronger layer
        # authors its FaceRigSkinShadingAPI attributes
        UsdShade.Material.Define(out, SKIN_MATERIAL).GetPrim().ApplyAPI("FaceRigSkinShadingAPI")
        UsdGeom.Scope.Define(out, f"{RENDER_FRAMES}")
        prim = UsdGeom.Scope.Define(out, f"{RENDER_FRAMES}/{name}").GetPrim()
        prim.CreateAttribute("faceRig:render:frame", Sdf.ValueTypeNames.Double).Set(
            float("nan") if settings.frame is None else float(settings.frame))
        prim.CreateAttribute("faceRig:render:source", Sdf.ValueTypeNames.String).Set(scene.source)
        prim.CreateAttribute("faceRig:render:albedo", Sdf.ValueTypeNames.String).Set(scene.albedo_source)
        prim.CreateAttribute("faceRig:render:samplesPerPixel", Sdf.ValueTypeNames.Int).Set(settings.spp)
        prim.CreateAttribute("faceRig:render:seed", Sdf.ValueTypeNames.Int).Set(settings.seed)
        prim.CreateAttribute("faceRig:render:boundary", Sdf.ValueTypeNames.Token).Set(settings.boundary)
        prim.CreateAttribute("faceRig:render:useShao", Sdf.ValueTypeNames.Bool).Set(settings.use_shao)
        prim.CreateAttribute("faceRig:render:tessellation", Sdf.ValueTypeNames.Token).Set(settings.tessellation)
        if scene.eyes:
            prim.CreateAttribute("faceRig:render:eyeOcclusion", Sdf.ValueTypeNames.String).Set(scene.eye_ao_source)
        if scene.teeth is not None:
            prim.CreateAttribute("faceRig:render:teethOcclusion", Sdf.ValueTypeNames.String).Set(
                scene.teeth_ao_source)
        _author_images(prim, result)


NO_AO = "_no_ao"
"""The suffix of the realtime image drawn with the eyes' and the teeth's AO off."""


def _write_realtime(folder: Path, method: str, image) -> None:
    """RGBA (alpha: the skin's coverage) and, where eyes or teeth were drawn, their coverage in channels
    ``eyes`` and ``teeth``."""
    extra = [(name, values) for name, values in (("eyes", image.eyes), ("teeth", image.teeth)) if values is not None]
    write_image(folder / f"realtime_{method}.exr", np.dstack([image.image, image.alpha] + [v for _, v in extra]),
                channel_names=["R", "G", "B", "A"] + [name for name, _ in extra])


def _read_rgba(path: Path) -> np.ndarray:
    return _read_channels(path)[0]


def _read_channels(path: Path) -> tuple[np.ndarray, list[str]]:
    import OpenImageIO as oiio

    buffer = oiio.ImageBuf(str(path))
    pixels = buffer.get_pixels(oiio.FLOAT)
    if pixels is None or pixels.ndim != 3 or pixels.shape[2] < 4:
        raise FaceRigError(f"{path}: not an RGBA image")
    return np.asarray(pixels, np.float32), list(buffer.spec().channelnames)


def compare_renders(actor_dir: Path | str, *, frame: float | None = None, write_sheets: bool = True) -> dict:
    """The image diffs of every rendered frame (or one) and of the skin patch: per approximation FLIP, PSNR and
    CIEDE2000 against the reference inside the skin mask, with a sheet ``renders/<frame>/sheet_<approximation>.png``;
    where the reference was rendered at a second seed, its noise floor (``reference_noise``: the two seeds
    against each other) and per approximation whether it is above it."""
    from scipy.ndimage import binary_erosion

    from facerig_usd.render.compare import compare_images, skin_mask, write_sheet

    actor_dir = Path(actor_dir).resolve()
    stage = open_actor(actor_dir, load_payloads=False)   # the scans are not drawn: their geometry stays unloaded
    frames = stage.GetPrimAtPath(f"{RENDER_FRAMES}")
    if not frames:
        raise FaceRigError(f"{actor_dir}: nothing rendered yet (run facerig render)")
    wanted = None if frame is None else frame_name(frame)
    report = {}
    for prim in frames.GetChildren():
        if wanted and prim.GetName() != wanted:
            continue
        reference_attr = prim.GetAttribute("faceRig:render:reference")
        if not reference_attr or not reference_attr.Get():
            raise FaceRigError(f"{prim.GetPath()}: no reference image (run facerig render --reference)")
        reference = _read_rgba(Path(reference_attr.Get().resolvedPath))
        entry = {}
        floor = None
        noise_attr = prim.GetAttribute("faceRig:render:referenceNoise")
        if noise_attr and noise_attr.Get() and noise_attr.Get().resolvedPath:
            # the reference against itself at the next seed: what its Monte Carlo noise alone gives
            noise = _read_rgba(Path(noise_attr.Get().resolvedPath))
            floor = compare_images(reference[..., :3], noise[..., :3], skin_mask(reference[..., 3], noise[..., 3]),
                                   match_gain=False)
            entry["reference_noise"] = floor.as_dict()
            if write_sheets:
                sheet = actor_dir / "renders" / prim.GetName() / "sheet_reference_noise.png"
                write_sheet(sheet, floor, title=f"{prim.GetName()}  reference | seed + 1 | FLIP {floor.flip:.3f}")
                entry["reference_noise"]["sheet"] = str(sheet.relative_to(actor_dir))
        for attribute in prim.GetAttributes():
            key = attribute.GetName()
            if not key.startswith("faceRig:render:realtime:"):
                continue
            method = key.rsplit(":", 1)[1]
            realtime, channel_names = _read_channels(Path(attribute.Get().resolvedPath))
            if realtime.shape[:2] != reference.shape[:2]:
                raise FaceRigError(f"{prim.GetPath()}: the {method} image is {realtime.shape[1]}x"
                                   f"{realtime.shape[0]}, the reference {reference.shape[1]}x{reference.shape[0]}"
                                   " (render both again at one size)")
            compared = {}
            without = method.endswith(NO_AO)
            if not without:
                compared[method] = compare_images(reference[..., :3], realtime[..., :3],
                                                  skin_mask(reference[..., 3], realtime[..., 3]))
            for part in ("eyes", "teeth"):
                if part not in channel_names:
                    continue
                # the eyes or the teeth by themselves, with no gain: both renderers light them as the same
                # diffuse surface
                inside = binary_erosion(realtime[..., channel_names.index(part)] > 0.999, iterations=1)
                if inside.any():
                    compared[f"{method.removesuffix(NO_AO)}_{part}{'_no_ao' if without else ''}"] = \
                        compare_images(reference[..., :3], realtime[..., :3], inside, match_gain=False)
            for key, diff in compared.items():
                entry[key] = diff.as_dict()
                if floor is not None:
                    entry[key]["above_noise_floor"] = bool(diff.flip > floor.flip)
                if write_sheets:
                    sheet = actor_dir / "renders" / prim.GetName() / f"sheet_{key}.png"
                    write_sheet(sheet, diff, title=f"{prim.GetName()}  reference | {key} | FLIP {diff.flip:.3f}")
                    entry[key]["sheet"] = str(sheet.relative_to(actor_dir))
        if wanted is None or entry:
            report[prim.GetName()] = entry
    if wanted and wanted not in report:
        raise FaceRigError(f"{actor_dir}: frame {frame:g} was not rendered (run facerig render --frame {frame:g})")
    return report
