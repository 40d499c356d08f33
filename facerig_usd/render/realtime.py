"""The realtime side: the project's GLSL skin shaders (``shaders/``, the files the engine exporter ships), drawn
headless with ModernGL on an EGL context (OpenGL 4.5 core; Mesa's llvmpipe where there is no GPU).

Approximations (the talk's Part 4): ``lambert``; ``one_pass``, ``lerp(DiffN, DiffG, ColorRatio)`` with the talk's
ratio, ``one_pass_mirror`` with ``1 - ColorRatio`` (the profile's reading: red the most blurred), and any other
ratio (a fitted one); ``texture_blur``, texture-space diffusion (d'Eon and Luebke, "Advanced Techniques for
Realistic Real-Time Skin Rendering", GPU Gems 3 ch. 14): the detail normal's irradiance in a UV lightmap (256 x
256, the talk's size), one vertical and one horizontal Gaussian blur per channel, whose variance is that of the
skin profile's five wider Gaussians in that chapter, and ColorRatio (the narrowest Gaussian's weight) of the
unblurred light. Four point lights, those marked ``shadowed`` through a shadow map (3x3 PCF), the others dimmed
by the vertex's SH visibility when ``use_shao``.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass
from importlib import resources

import numpy as np

from facerig_usd.errors import FaceRigError
from facerig_usd.render.scene import (SKIN1_REFLECTANCE, SKIN_IOR, TEETH_ALBEDO, Camera, PointLight, RenderEye,
                                      RenderMesh, RenderTeeth, eye_albedo)

__all__ = ["TESSELLATION", "SPECULAR", "PCAMap", "COLOR_RATIO", "PROFILE_VARIANCES_MM2", "PROFILE_WEIGHTS", "APPROXIMATIONS", "RealtimeImage",
           "Approximation", "approximation", "blur_sigma_mm", "uv_mm_per_unit", "shader_source", "gl_context",
           "render_realtime"]

COLOR_RATIO = (0.233, 0.455, 0.649)
"""The talk's ColorRatio: the weight of the skin profile's narrowest Gaussian per channel (GPU Gems 3, 14.4)."""
PROFILE_VARIANCES_MM2 = np.array([0.0064, 0.0484, 0.187, 0.567, 1.99, 7.41])
"""The six-Gaussian skin profile of GPU Gems 3 ch. 14 (d'Eon and Luebke's fit to a three-layer skin model):
variances in mm^2 ..."""
PROFILE_WEIGHTS = np.array([[0.233, 0.455, 0.649], [0.100, 0.336, 0.344], [0.118, 0.198, 0.0],
                            [0.113, 0.007, 0.007], [0.358, 0.004, 0.0], [0.078, 0.0, 0.0]])
"""... and their RGB weights."""

MODES = {"lambert": 0, "one_pass": 1, "texture_blur": 2}
TESSELLATION = ("off", "adaptive", "everywhere")
SPECULAR = ("off", "add", "only")
"""What the skin shader draws of the boundary's specular reflection: none, added to the diffuse, or it alone."""


@dataclass(frozen=True)
class Approximation:
    """One way to shade the skin: a shader mode and its ColorRatio."""

    name: str
    mode: str
    color_ratio: tuple[float, float, float] = COLOR_RATIO
    lightmap_size: int = 256


APPROXIMATIONS = {
    "lambert": Approximation("lambert", "lambert"),
    "one_pass": Approximation("one_pass", "one_pass"),
    "one_pass_mirror": Approximation("one_pass_mirror", "one_pass", tuple(1.0 - c for c in COLOR_RATIO)),
    "texture_blur": Approximation("texture_blur", "texture_blur"),
}


def approximation(name: str, color_ratio: tuple[float, float, float] | None = None) -> Approximation:
    """A named approximation, or the one-pass blend with another ratio (``one_pass_fitted``)."""
    if color_ratio is not None:
        return Approximation(name, "one_pass", tuple(float(c) for c in color_ratio))
    if name not in APPROXIMATIONS:
        raise FaceRigError(f"unknown approximation {name!r} (choose from {', '.join(APPROXIMATIONS)})")
    return APPROXIMATIONS[name]


PCA_REGIONS, PCA_COMPONENTS = 8, 16
"""The most regions and components per region the skin shader's reconstruction takes (skin.frag)."""


@dataclass
class PCAMap:
    """A frame's map (diffuse or normal) as the compressed rig holds it: the basis's components ``basis`` (K, S,
    S) and region masks ``masks`` (R, S, S) over the zoom ``window`` (u0, v0, u1, v1), row 0 at its top, and the
    frame's weights ``weights`` (3, R, K); the map given with it is the basis's mean."""

    basis: np.ndarray
    masks: np.ndarray
    window: tuple[float, float, float, float]
    weights: np.ndarray


@dataclass
class RealtimeImage:
    """A realtime render: (H, W, 3) linear float32, coverage (H, W), the frame time in ms (the passes' draws
    to the finish, without compiling the shaders, uploading the textures or reading back) and the triangles."""

    image: np.ndarray
    alpha: np.ndarray
    milliseconds: float
    triangles: int
    eyes: np.ndarray | None = None          # (H, W) coverage of the eyes where they were drawn (alpha: the skin's)
    teeth: np.ndarray | None = None         # (H, W) coverage of the teeth where they were drawn


def blur_sigma_mm() -> np.ndarray:
    """Per channel, the standard deviation (mm) of one Gaussian with the variance of the profile's five wider
    Gaussians, weighted as in the profile."""
    weights = PROFILE_WEIGHTS[1:]
    variance = (weights * PROFILE_VARIANCES_MM2[1:, None]).sum(0) / np.maximum(weights.sum(0), 1e-12)
    return np.sqrt(variance)


def uv_mm_per_unit(mesh: RenderMesh) -> float:
    """How many mm of skin one unit of UV spans, over the whole mesh (the square root of the area ratio)."""
    p, t = mesh.positions, mesh.uv
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    uv_area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum()
    return float(np.sqrt(area / max(uv_area, 1e-20)) * mesh.mm_per_unit)


def shader_source(name: str) -> str:
    """A shader of ``facerig_usd/render/shaders`` with its ``#include "file"`` lines replaced by the file."""
    folder = resources.files("facerig_usd.render") / "shaders"

    def expand(text: str) -> str:
        return re.sub(r'^#include "([^"]+)"\s*$', lambda match: expand((folder / match.group(1)).read_text()), text,
                      flags=re.M)

    return expand((folder / name).read_text())


_CONTEXT = None


def gl_context():
    """The process's headless OpenGL 4.5 context (EGL), made once."""
    global _CONTEXT
    if _CONTEXT is None:
        try:
            import moderngl
        except ImportError as error:
            raise FaceRigError(f"the realtime renderer needs moderngl ({error}); pip install moderngl") from error
        try:
            _CONTEXT = moderngl.create_standalone_context(backend="egl", require=450)
        except Exception as error:     # moderngl raises plain Exception for a missing EGL or driver
            raise FaceRigError(
                f"no headless OpenGL 4.5 context ({error}): install the system packages libegl1, libegl-mesa0 "
                "and libgl1-mesa-dri (Mesa's EGL and llvmpipe; `bash .ci/install` does)") from error
    return _CONTEXT


def _texture(ctx, image: np.ndarray, *, mipmaps: bool = True):
    """A float texture of an image whose row 0 is at v = 1 (flipped: OpenGL's row 0 is t = 0)."""
    pixels = np.ascontiguousarray(np.flipud(np.asarray(image, np.float32)[..., :3]))
    texture = ctx.texture((pixels.shape[1], pixels.shape[0]), 3, pixels.tobytes(), dtype="f4")
    texture.repeat_x = texture.repeat_y = False
    if mipmaps:
        texture.build_mipmaps()
        import moderngl

        texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
    return texture


def _pca_textures(ctx, pca: PCAMap):
    """The basis and the masks as float texture arrays (rows flipped: OpenGL's row 0 is t = 0)."""
    import moderngl

    if len(pca.basis) > PCA_COMPONENTS or len(pca.masks) > PCA_REGIONS:
        raise FaceRigError(f"the skin shader rebuilds at most {PCA_COMPONENTS} components in {PCA_REGIONS} "
                           f"regions; the basis has {len(pca.basis)} in {len(pca.masks)}")
    out = []
    for layers in (pca.basis, pca.masks):
        layers = np.ascontiguousarray(np.asarray(layers, np.float32)[:, ::-1])
        texture = ctx.texture_array((layers.shape[2], layers.shape[1], layers.shape[0]), 1, layers.tobytes(),
                                    dtype="f4")
        texture.repeat_x = texture.repeat_y = False
        texture.build_mipmaps()          # as the albedo and normal maps are: the same filtering for the change
        texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        out.append(texture)
    return out


def _vertex_data(mesh: RenderMesh) -> np.ndarray:
    count = 3 * mesh.triangle_count
    shao = mesh.shao.reshape(count, 9) if mesh.shao is not None else np.zeros((count, 9))
    border = mesh.border.reshape(count, 1) if mesh.border is not None else np.zeros((count, 1))
    return np.ascontiguousarray(np.column_stack([
        mesh.positions.reshape(count, 3), mesh.normals.reshape(count, 3), mesh.tangents.reshape(count, 3),
        mesh.signs.reshape(count, 1), mesh.uv.reshape(count, 2), shao, border]).astype(np.float32))


def _light_matrix(light: PointLight, mesh: RenderMesh) -> np.ndarray:
    lo, hi = mesh.positions.reshape(-1, 3).min(0), mesh.positions.reshape(-1, 3).max(0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * np.linalg.norm(hi - lo)
    distance = np.linalg.norm(np.subtract(light.position, centre))
    fov = 2.0 * np.degrees(np.arcsin(min(radius / distance, 0.99))) * 1.05
    camera = Camera(tuple(light.position), tuple(centre), _up_for(np.subtract(centre, light.position)), fov, 1, 1)
    return camera.projection(max(distance - radius * 1.2, distance * 0.01), distance + radius * 1.2) @ camera.view()


def _up_for(direction: np.ndarray) -> tuple[float, float, float]:
    direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    return (0.0, 0.0, 1.0) if abs(direction[1]) > 0.9 else (0.0, 1.0, 0.0)


def render_realtime(mesh: RenderMesh, albedo: np.ndarray, camera: Camera, lights: list[PointLight],
                    method: Approximation, *, normal_map: np.ndarray | None = None, use_shao: bool = True,
                    lightmap_size: int | None = None, shadow_size: int = 2048,
                    reflectance: np.ndarray | None = None, tessellation: str = "off", max_level: float = 8.0,
                    silhouette_band: float = 0.3, pca: PCAMap | None = None,
                    pca_normal: PCAMap | None = None, eyes: list[RenderEye] | None = None,
                    use_eye_ao: bool = True, ambient: tuple[float, float, float] = (0.0, 0.0, 0.0),
                    teeth: RenderTeeth | None = None, use_teeth_ao: bool = True, specular: str = "off",
                    roughness: float = 0.3, specular_mask: np.ndarray | None = None) -> RealtimeImage:
    """Draw the skin with one approximation; ``albedo`` and ``normal_map`` (tangent space, 0.5 n + 0.5) have row
    0 at v = 1. ``reflectance`` multiplies the albedo (default: skin1's diffuse reflectance times the boundary's
    normal transmission, what the reference's boundary over its medium gives the albedo map).

    ``tessellation``: ``"off"``, ``"adaptive"`` (edges split up to ``max_level`` where a vertex is near the
    silhouette, ``|n.v| < silhouette_band``) or ``"everywhere"`` (every edge at ``max_level``), Phong-tessellated
    in the tessellation shaders; the image's ``triangles`` are then those the tessellator made. ``pca``: the
    albedo rebuilt per texel from the compressed rig's components and the frame's weights (``albedo`` is then
    the basis's mean). ``eyes``: eyeballs drawn after the skin with ``eye.frag`` (their lat-long albedo, and
    their AO on the unshadowed lights unless ``use_eye_ao`` is off); the image's ``eyes`` is where they show.
    ``teeth``: drawn the same way with ``teeth.frag`` (:data:`TEETH_ALBEDO`, their per-vertex AO from a light in
    front unless ``use_teeth_ao`` is off); the image's ``teeth`` is where they show.
    ``specular``: ``"off"`` (the diffuse alone, as the image diffs compare it), ``"add"`` or ``"only"``: the
    boundary's reflection of the lamps, GGX of alpha ``roughness`` and the skin's IOR as the reference's rough
    dielectric, under the same visibility as the diffuse (the environment's is left out), times
    ``specular_mask`` (H, W), the AO map (the talk's "AO: use as specular mask"), where given.
    ``ambient``: the radiance of a uniform environment (a sky), on the skin through the SH visibility (with
    ``use_shao``) and on the eyes through their AO."""
    import moderngl

    lightmap_size = lightmap_size or method.lightmap_size
    if specular not in SPECULAR:
        raise FaceRigError(f"specular must be one of {', '.join(SPECULAR)}, not '{specular}'")
    if tessellation not in TESSELLATION:
        raise FaceRigError(f"tessellation must be one of {', '.join(TESSELLATION)}, not '{tessellation}'")
    if len(lights) > 4:
        raise FaceRigError(f"the skin shader takes 4 lights; {len(lights)} given")
    ctx = gl_context()
    if reflectance is None:
        f0 = ((SKIN_IOR - 1.0) / (SKIN_IOR + 1.0)) ** 2
        reflectance = SKIN1_REFLECTANCE * (1.0 - f0)
    lights = list(lights) + [PointLight((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))] * (4 - len(lights))
    data = _vertex_data(mesh)
    vbo = ctx.buffer(data.tobytes())
    layout = "3f 3f 4f 2f 3f 3f 3f 1f"
    names = ["in_position", "in_normal", "in_tangent", "in_uv", "in_sh0", "in_sh1", "in_sh2", "in_border"]
    released = [vbo]

    def program(vertex: str, fragment: str, tessellated: bool = False):
        stages = {"tess_control_shader": shader_source("skin.tesc"),
                  "tess_evaluation_shader": shader_source("skin.tese")} if tessellated else {}
        prog = ctx.program(vertex_shader=shader_source(vertex), fragment_shader=shader_source(fragment), **stages)
        released.append(prog)
        return prog

    def vao(prog, only_position: bool = False):
        if only_position:
            array = ctx.vertex_array(prog, [(vbo, "3f 76x", "in_position")])
        else:
            # attributes a program does not read are skipped over (ModernGL refuses to bind them)
            used = [name for name in names if name in prog]
            skipping = " ".join(f if name in used else f"{int(f[:-1]) * 4}x" for f, name in zip(layout.split(), names))
            array = ctx.vertex_array(prog, [(vbo, skipping, *used)])
        released.append(array)
        return array

    try:
        albedo_texture = _texture(ctx, albedo)
        normal_texture = _texture(ctx, normal_map if normal_map is not None else np.full((4, 4, 3), 0.5, np.float32))
        mask = np.ones((4, 4), np.float32) if specular_mask is None else np.asarray(specular_mask, np.float32)
        mask_texture = _texture(ctx, np.repeat(mask[..., None], 3, axis=-1))
        released.append(mask_texture)
        if normal_map is None:
            normal_texture.write(np.tile(np.array([0.5, 0.5, 1.0], np.float32), (16, 1)).tobytes())
        released += [albedo_texture, normal_texture]
        empty = PCAMap(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), (0.0, 0.0, 1.0, 1.0), np.zeros((3, 1, 1)))
        pca_sets = [pca or empty, pca_normal or empty]
        pca_textures = [t for one in pca_sets for t in _pca_textures(ctx, one)]
        released += pca_textures
        pca_weights = np.zeros((2, 3 * PCA_REGIONS * PCA_COMPONENTS), np.float32)
        for k, one in enumerate(pca_sets):
            packed = np.asarray(one.weights, np.float32).reshape(-1)    # (3, R, K): [(c * R + r) * K + k]
            pca_weights[k, :len(packed)] = packed
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        tessellated = tessellation != "off"
        programs = {"depth": program("depth.vert", "depth.frag"),
                    "skin": program("skin_tess.vert" if tessellated else "skin.vert", "skin.frag", tessellated)}
        if method.mode == "texture_blur":
            programs["lightmap"] = program("skin.vert", "lightmap.frag")
            programs["blur"] = program("fullscreen.vert", "blur.frag")
        start = time.perf_counter()     # the frame: compiling the shaders is not part of it

        # the shadowed light's depth map
        shadowed = [i for i, light in enumerate(lights) if light.shadowed]
        shadow_matrix = _light_matrix(lights[shadowed[0]], mesh) if shadowed else np.eye(4)
        shadow_texture = ctx.depth_texture((shadow_size, shadow_size))
        shadow_texture.compare_func = ""
        shadow_texture.repeat_x = shadow_texture.repeat_y = False
        shadow_fbo = ctx.framebuffer(depth_attachment=shadow_texture)
        released += [shadow_texture, shadow_fbo]
        if shadowed:
            depth = programs["depth"]
            depth["view_projection"].write(shadow_matrix.T.astype("f4").tobytes())
            shadow_fbo.use()
            ctx.viewport = (0, 0, shadow_size, shadow_size)
            shadow_fbo.clear(depth=1.0)
            vao(depth, only_position=True).render(moderngl.TRIANGLES)

        def set_lighting(prog, eyes_only: bool = False) -> None:
            prog["light_position"].write(np.array([l.position for l in lights], "f4").tobytes())
            prog["light_intensity"].write(np.array([l.intensity for l in lights], "f4").tobytes())
            prog["light_shadowed"].write(np.array([1 if l.shadowed else 0 for l in lights], "i4").tobytes())
            prog["shadow_matrix"].write(shadow_matrix.T.astype("f4").tobytes())
            prog["shadow_bias"].value = 2e-4
            if "ambient" in prog:
                prog["ambient"].value = tuple(float(c) for c in ambient)
            shadow_texture.use(location=1)
            prog["shadow_map"].value = 1
            if eyes_only:
                return
            prog["use_shao"].value = int(bool(use_shao) and mesh.shao is not None)
            prog["use_normal_map"].value = int(normal_map is not None)
            normal_texture.use(location=2)
            prog["normal_map"].value = 2
            # the array samplers need units of their own even when unused: two sampler types on one unit fail
            # the draw
            for unit, (name, texture) in enumerate(zip(("pca_diffuse_basis", "pca_diffuse_masks",
                                                        "pca_normal_basis", "pca_normal_masks"), pca_textures)):
                texture.use(location=5 + unit)
                if name in prog:
                    prog[name].value = 5 + unit
            for name, values in (("use_pca", [int(pca is not None), int(pca_normal is not None)]),
                                 ("pca_components", [len(one.basis) for one in pca_sets]),
                                 ("pca_regions", [len(one.masks) for one in pca_sets])):
                if name in prog:
                    prog[name].write(np.asarray(values, "i4").tobytes())
            if "pca_window" in prog:
                prog["pca_window"].write(np.asarray([one.window for one in pca_sets], "f4").tobytes())
            if "pca_weights" in prog:
                prog["pca_weights"].write(pca_weights.tobytes())

        blurred = None
        if method.mode == "texture_blur":
            blurred = _lightmap(ctx, mesh, programs, vao, set_lighting, lightmap_size, released)

        skin = programs["skin"]
        set_lighting(skin)
        distance = float(np.linalg.norm(np.subtract(camera.position, camera.target)))
        extent = np.linalg.norm(np.ptp(mesh.positions.reshape(-1, 3), axis=0))
        view_projection = camera.projection(max(distance - extent, distance * 0.01), distance + extent) @ camera.view()
        skin["view_projection"].write(view_projection.T.astype("f4").tobytes())
        if tessellated:
            skin["eye"].value = tuple(float(c) for c in camera.position)
            skin["silhouette_band"].value = float(silhouette_band)
            skin["tessellate_everywhere"].value = int(tessellation == "everywhere")
            skin["max_level"].value = float(max_level)
            skin["phong_alpha"].value = 0.75
        else:
            skin["uv_space"].value = 0
        skin["mode"].value = MODES[method.mode]
        skin["specular_mode"].value = SPECULAR.index(specular)
        skin["camera_position"].value = tuple(float(c) for c in camera.position)
        skin["roughness"].value = float(roughness)
        skin["ior"].value = float(SKIN_IOR)
        skin["use_specular_mask"].value = int(specular_mask is not None)
        mask_texture.use(location=9)
        skin["specular_mask"].value = 9
        skin["color_ratio"].value = tuple(float(c) for c in method.color_ratio)
        skin["reflectance"].value = tuple(float(c) for c in reflectance)
        albedo_texture.use(location=0)
        skin["albedo_map"].value = 0
        if blurred is not None:
            blurred.use(location=3)
            skin["blurred_irradiance"].value = 3
        colour = ctx.texture((camera.width, camera.height), 4, dtype="f4")
        material = ctx.texture((camera.width, camera.height), 4, dtype="f1")
        depth_buffer = ctx.depth_renderbuffer((camera.width, camera.height))
        target = ctx.framebuffer(color_attachments=[colour, material], depth_attachment=depth_buffer)
        released += [colour, material, depth_buffer, target]
        target.use()
        ctx.viewport = (0, 0, camera.width, camera.height)
        target.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        query = ctx.query(primitives=True)
        with query:
            if tessellated:
                ctx.patch_vertices = 3
                vao(skin).render(moderngl.PATCHES)
            else:
                vao(skin).render(moderngl.TRIANGLES)
            if eyes:
                _draw_eyes(ctx, eyes, program("eye.vert", "eye.frag"), view_projection, set_lighting, use_eye_ao,
                           released)
            if teeth is not None:
                _draw_teeth(ctx, teeth, program("teeth.vert", "teeth.frag"), view_projection, set_lighting,
                            use_teeth_ao, released)
        ctx.finish()
        milliseconds = (time.perf_counter() - start) * 1000.0
        pixels = np.frombuffer(target.read(components=4, dtype="f4"), np.float32)
        pixels = np.flipud(pixels.reshape(camera.height, camera.width, 4))
        where_eyes = where_teeth = None
        alpha = pixels[..., 3]
        if eyes or teeth is not None:
            ids = np.frombuffer(target.read(components=4, attachment=1), np.uint8)
            ids = np.flipud(ids.reshape(camera.height, camera.width, 4)).astype(np.float32) / 255.0
            if eyes:
                where_eyes = np.ascontiguousarray(ids[..., 0])
            if teeth is not None:
                where_teeth = np.ascontiguousarray(ids[..., 1])
            alpha = alpha * (1.0 - ids[..., 0]) * (1.0 - ids[..., 1])
        return RealtimeImage(np.ascontiguousarray(pixels[..., :3]), np.ascontiguousarray(alpha),
                             milliseconds, int(query.primitives), where_eyes, where_teeth)
    finally:
        for thing in reversed(released):
            thing.release()


def _draw_eyes(ctx, eyes: list[RenderEye], prog, view_projection: np.ndarray, set_lighting, use_eye_ao: bool,
               released: list) -> None:
    """Draw the eyeballs into the bound framebuffer with the skin's lights and shadow map."""
    import moderngl

    set_lighting(prog, eyes_only=True)
    prog["view_projection"].write(view_projection.T.astype("f4").tobytes())
    albedo = _texture(ctx, eye_albedo())
    albedo.repeat_x = True             # longitude wraps behind the eye
    released.append(albedo)
    albedo.use(location=3)
    prog["eye_albedo"].value = 3
    for eye in eyes:
        occlusion = _texture(ctx, (eye.ao if eye.ao is not None else np.ones((2, 4), np.float32))[..., None]
                             .repeat(3, -1))
        occlusion.repeat_x = True
        released.append(occlusion)
        occlusion.use(location=4)
        prog["eye_occlusion"].value = 4
        prog["use_eye_ao"].value = int(bool(use_eye_ao) and eye.ao is not None)
        prog["eye_centre"].value = tuple(float(c) for c in eye.centre)
        data = np.ascontiguousarray(np.column_stack([eye.positions.reshape(-1, 3), eye.normals.reshape(-1, 3)])
                                    .astype(np.float32))
        buffer = ctx.buffer(data.tobytes())
        array = ctx.vertex_array(prog, [(buffer, "3f 3f", "in_position", "in_normal")])
        released += [buffer, array]
        array.render(moderngl.TRIANGLES)


def _draw_teeth(ctx, teeth: RenderTeeth, prog, view_projection: np.ndarray, set_lighting, use_teeth_ao: bool,
                released: list) -> None:
    """Draw the teeth into the bound framebuffer with the skin's lights and shadow map."""
    import moderngl

    set_lighting(prog, eyes_only=True)
    prog["view_projection"].write(view_projection.T.astype("f4").tobytes())
    prog["teeth_albedo"].value = tuple(float(c) for c in TEETH_ALBEDO)
    prog["use_teeth_ao"].value = int(bool(use_teeth_ao) and teeth.ao is not None)
    ao = teeth.ao if teeth.ao is not None else np.ones(teeth.positions.shape[:2], np.float32)
    data = np.ascontiguousarray(np.column_stack([teeth.positions.reshape(-1, 3), teeth.normals.reshape(-1, 3),
                                                 ao.reshape(-1, 1)]).astype(np.float32))
    buffer = ctx.buffer(data.tobytes())
    array = ctx.vertex_array(prog, [(buffer, "3f 3f 1f", "in_position", "in_normal", "in_ao")])
    released += [buffer, array]
    array.render(moderngl.TRIANGLES)


def _lightmap(ctx, mesh: RenderMesh, programs: dict, vao, set_lighting, size: int, released: list):
    """Texture-space diffusion's lightmap, blurred vertically then horizontally."""
    import moderngl

    textures = [ctx.texture((size, size), 4, dtype="f4") for _ in range(3)]
    for texture in textures:
        texture.repeat_x = texture.repeat_y = False
        texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
    targets = [ctx.framebuffer(color_attachments=[t]) for t in textures]
    released += textures + targets
    light = programs["lightmap"]
    set_lighting(light)
    light["uv_space"].value = 1
    targets[0].use()
    ctx.viewport = (0, 0, size, size)
    targets[0].clear(0.0, 0.0, 0.0, 0.0)
    ctx.disable(moderngl.DEPTH_TEST)
    vao(light).render(moderngl.TRIANGLES)
    blur = programs["blur"]
    sigma = blur_sigma_mm() / (uv_mm_per_unit(mesh) / size)
    blur["sigma"].value = tuple(float(s) for s in sigma)
    empty = ctx.vertex_array(blur, [])
    released.append(empty)
    for source, target, direction in ((0, 1, (0.0, 1.0)), (1, 2, (1.0, 0.0))):
        targets[target].use()
        targets[target].clear(0.0, 0.0, 0.0, 0.0)
        textures[source].use(location=4)
        blur["source"].value = 4
        blur["direction"].value = direction
        empty.render(moderngl.TRIANGLES, vertices=3)
    ctx.enable(moderngl.DEPTH_TEST)
    return textures[2]
