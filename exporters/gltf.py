"""``gltf``: the rig and one take as a glTF 2.0 binary (.glb), written with pygltflib, buffers packed with numpy.

Y up and metres, whatever the actor's axes and units. Vertices are split where the UVs are discontinuous (the
rig's face-varying ``st``), the morph deltas remapped to the split vertices. Morph targets are relative POSITION
and NORMAL deltas of the shapes the take uses (any non-zero weight; the regional split reaches hundreds on an
ICT rig), named in ``mesh.extras.targetNames``; dense accessors by default, sparse ones (each with a zeroed
bufferView, no ``target`` on the sparse views) as an option. One animation: the weights channel (LINEAR, or STEP)
on the head mesh's node and the head's rigid motion as translation and rotation of its parent node, time =
(time code - start) / timeCodesPerSecond. The neutral's diffuse, normal and AO maps as PNG in the binary.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pygltflib as gl
from scipy.spatial.transform import Rotation

from facerig_usd.errors import FaceRigError
from facerig_usd.exporters.base import ExportOptions, ExportReport, prepare_output, replace_output, temporary_beside
from facerig_usd.exporters.rig import ExportRig, read_export_rig
from facerig_usd.exporters.usd import per_take_outputs
from facerig_usd.files import write_image
from facerig_usd.geometry.mesh import fan_corners, vertex_normals
from facerig_usd.geometry.tangents import tangent_frames
from facerig_usd.stage import open_actor

__all__ = ["NAME", "DESCRIPTION", "SUFFIX", "export", "to_gltf_frame", "split_vertices", "build_gltf",
           "head_motion"]

NAME = "gltf"
DESCRIPTION = ("glTF 2.0 binary (.glb): Y up, metres, vertices split at UV seams, the take's morph targets "
               "(POSITION and NORMAL deltas) and weights animation, the head's motion, PNG textures")
SUFFIX = ".glb"

_FLOAT, _UINT32 = 5126, 5125
_ARRAY, _ELEMENTS = 34962, 34963


def to_gltf_frame(up_axis: str, meters_per_unit: float) -> np.ndarray:
    """(4, 4) column-vector matrix from the actor's frame to glTF's (Y up, metres)."""
    turn = np.eye(3)
    if up_axis == "Z":                       # +Z up to +Y up, -Y forward to +Z: a -90 degree turn about X
        turn = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    out = np.eye(4)
    out[:3, :3] = turn * meters_per_unit
    return out


def split_vertices(counts: np.ndarray, indices: np.ndarray, uv: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Split the rig's vertices where the face-varying UVs differ: (source vertex of each glTF vertex, the
    triangles in glTF vertices (T, 3), each glTF vertex's UV or None)."""
    corners = fan_corners(counts)                             # (T, 3) face-vertex positions
    if uv is None:
        return np.arange(int(indices.max()) + 1), indices[corners], None
    key = np.column_stack([indices.astype(np.float64), np.round(uv, 7)])
    unique, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    return indices[first], inverse[corners], uv[first]


def head_motion(rig: ExportRig) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the head's rigid motion in the actor's frame as (F, 3, 3) rotations and (F, 3) translations
    (column vectors: p' = R p + t), from the head joint's skinning transform (its animated local transform
    after the inverse of its bind transform)."""
    take = rig.take
    bind = rig.bind_transforms[0]                       # row-vector
    inverse_bind = np.linalg.inv(bind)
    rotations = Rotation.from_quat(take.head_rotation).as_matrix()
    out_r = np.empty((len(take.times), 3, 3))
    out_t = np.empty((len(take.times), 3))
    for f in range(len(take.times)):
        local = np.eye(4)
        local[:3, :3] = rotations[f].T * take.scales[f, 0][:, None]    # row-vector: rows are the rotated axes
        local[3, :3] = take.head_translation[f]
        skin = inverse_bind @ local                     # row-vector: p_world = p_bind @ skin
        out_r[f] = skin[:3, :3].T
        out_t[f] = skin[3, :3]
    return out_r, out_t


def _tangents(rig: ExportRig, triangles: np.ndarray, vertices: int, turn: np.ndarray) -> np.ndarray:
    """(N, 4) glTF TANGENTs of the split vertices: the MikkTSpace frames the normal map was baked in (USD's V up,
    so the bitangent ``w * cross(N, T)`` points up the image, as glTF's normal textures want)."""
    frames = tangent_frames(rig.points, rig.triangles, rig.uv[fan_corners(rig.counts)])
    corner = np.zeros(vertices, np.int64)
    corner[triangles.reshape(-1)[::-1]] = np.arange(triangles.size)[::-1]    # each vertex's first corner
    tangents = frames.tangents.reshape(-1, 3)[corner] @ turn.T
    signs = np.where(frames.signs.reshape(-1)[corner] < 0, -1.0, 1.0)
    return np.column_stack([tangents, signs]).astype(np.float32)


class _Packer:
    """One binary buffer, each view 4-byte aligned."""

    def __init__(self, doc: gl.GLTF2) -> None:
        self.doc, self.blob = doc, io.BytesIO()
        self.zero_views: dict[int, int] = {}

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.blob.tell()) % 4
        self.blob.write(b"\0" * pad)
        offset = self.blob.tell()
        self.blob.write(data)
        self.doc.bufferViews.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target))
        return len(self.doc.bufferViews) - 1

    def accessor(self, array: np.ndarray, kind: str, *, target: int | None = None, bounds: bool = False) -> int:
        array = np.ascontiguousarray(array)
        component = _UINT32 if array.dtype == np.uint32 else _FLOAT
        view = self.view(array.tobytes(), target)
        accessor = gl.Accessor(bufferView=view, componentType=component, count=len(array), type=kind)
        if bounds:
            flat = array.reshape(len(array), -1)
            accessor.min = [float(x) for x in flat.min(0)]
            accessor.max = [float(x) for x in flat.max(0)]
        self.doc.accessors.append(accessor)
        return len(self.doc.accessors) - 1

    def sparse_accessor(self, dense: np.ndarray) -> int:
        """A VEC3 float accessor whose non-zero rows are sparse; its base one zeroed bufferView that every sparse
        accessor of its size shares (importers that ignore a base without a bufferView crash otherwise)."""
        dense = np.ascontiguousarray(dense, np.float32)
        rows = np.flatnonzero(np.abs(dense).max(1) > 0).astype(np.uint32)
        if dense.nbytes not in self.zero_views:
            self.zero_views[dense.nbytes] = self.view(np.zeros_like(dense).tobytes(), _ARRAY)
            self.doc.bufferViews[-1].byteStride = 12       # a view shared by vertex accessors names its stride
        base = self.zero_views[dense.nbytes]
        accessor = gl.Accessor(bufferView=base, componentType=_FLOAT, count=len(dense), type=gl.VEC3,
                               min=[float(x) for x in dense.min(0)], max=[float(x) for x in dense.max(0)])
        if len(rows):
            indices = gl.AccessorSparseIndices(bufferView=self.view(rows.tobytes()), componentType=_UINT32)
            values = gl.AccessorSparseValues(bufferView=self.view(dense[rows].tobytes()))
            accessor.sparse = gl.Sparse(count=len(rows), indices=indices, values=values)
        self.doc.accessors.append(accessor)
        return len(self.doc.accessors) - 1


def _png(pixels: np.ndarray, srgb: bool) -> bytes:
    """An 8-bit PNG's bytes (sRGB-encoded with ``srgb``)."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "map.png"
        write_image(path, np.clip(np.asarray(pixels, np.float32), 0.0, 1.0), srgb=srgb)
        return path.read_bytes()


def build_gltf(rig: ExportRig, options: ExportOptions) -> tuple[gl.GLTF2, bytes, dict]:
    """The document, its binary buffer, and what it holds (targets, vertices, frames)."""
    doc = gl.GLTF2(asset=gl.Asset(version="2.0", generator="facerig-usd"), scene=0, scenes=[gl.Scene(nodes=[0])])
    packer = _Packer(doc)
    frame = to_gltf_frame(rig.up_axis, rig.meters_per_unit)
    linear, turn = frame[:3, :3], frame[:3, :3] / rig.meters_per_unit
    source, triangles, uv = split_vertices(rig.counts, rig.indices, rig.uv)
    rig_normals = vertex_normals(rig.points, rig.triangles)
    positions = (rig.points @ linear.T)[source].astype(np.float32)
    normals = (rig_normals @ turn.T)[source].astype(np.float32)
    attributes = gl.Attributes(POSITION=packer.accessor(positions, gl.VEC3, target=_ARRAY, bounds=True),
                               NORMAL=packer.accessor(normals, gl.VEC3, target=_ARRAY))
    if uv is not None:
        st = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]).astype(np.float32)   # glTF's origin is the top left
        attributes.TEXCOORD_0 = packer.accessor(st, gl.VEC2, target=_ARRAY)
        if options.textures and "normal" in rig.maps:
            attributes.TANGENT = packer.accessor(_tangents(rig, triangles, len(source), turn), gl.VEC4,
                                                 target=_ARRAY)
    index = packer.accessor(triangles.reshape(-1).astype(np.uint32), gl.SCALAR, target=_ELEMENTS)
    take = rig.take
    if take is not None:
        used = np.flatnonzero(np.abs(take.weights).max(0) > 0)
    else:
        used = np.arange(len(rig.shapes))
    shapes = [rig.shapes[i] for i in used]
    targets = []
    for shape in shapes:
        delta = np.zeros((len(rig.points), 3))
        delta[shape.indices] = shape.offsets
        position_delta = (delta @ linear.T)[source].astype(np.float32)
        normal_delta = np.zeros((len(rig.points), 3))
        if shape.normal_offsets is not None:
            normal_delta[shape.indices] = shape.normal_offsets
        normal_delta = (normal_delta @ turn.T)[source].astype(np.float32)
        if options.sparse:
            targets.append({"POSITION": packer.sparse_accessor(position_delta),
                            "NORMAL": packer.sparse_accessor(normal_delta)})
        else:
            targets.append({"POSITION": packer.accessor(position_delta, gl.VEC3, target=_ARRAY, bounds=True),
                            "NORMAL": packer.accessor(normal_delta, gl.VEC3, target=_ARRAY)})
    primitive = gl.Primitive(attributes=attributes, indices=index, mode=4, targets=targets or None)
    material = _material(doc, packer, rig) if options.textures and rig.maps else None
    primitive.material = material
    mesh = gl.Mesh(name="Head", primitives=[primitive], extras={"targetNames": [s.name for s in shapes]})
    if shapes:
        mesh.weights = [0.0] * len(shapes)
    doc.meshes.append(mesh)
    doc.nodes.append(gl.Node(name=rig.actor, children=[1]))
    doc.nodes.append(gl.Node(name="HeadMotion", children=[2]))
    doc.nodes.append(gl.Node(name="Head", mesh=0))
    for extra in rig.extras:
        extra_source = np.arange(len(extra.points))
        extra_normals = vertex_normals(extra.points, extra.triangles)
        attrs = gl.Attributes(
            POSITION=packer.accessor((extra.points @ linear.T).astype(np.float32), gl.VEC3, target=_ARRAY,
                                     bounds=True),
            NORMAL=packer.accessor((extra_normals @ turn.T)[extra_source].astype(np.float32), gl.VEC3,
                                   target=_ARRAY))
        ids = packer.accessor(extra.triangles.reshape(-1).astype(np.uint32), gl.SCALAR, target=_ELEMENTS)
        colour = [0.9, 0.9, 0.88, 1.0] if extra.kind == "eye" else [0.85, 0.82, 0.7, 1.0]
        doc.materials.append(gl.Material(name=f"{extra.name}_material", pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorFactor=colour, metallicFactor=0.0, roughnessFactor=0.3)))
        doc.meshes.append(gl.Mesh(name=extra.name, primitives=[gl.Primitive(
            attributes=attrs, indices=ids, mode=4, material=len(doc.materials) - 1)]))
        doc.nodes.append(gl.Node(name=extra.name, mesh=len(doc.meshes) - 1))
        doc.nodes[1].children.append(len(doc.nodes) - 1)
    frames = 0
    if take is not None:
        frames = len(take.times)
        seconds = ((take.times - take.times[0]) / rig.fps).astype(np.float32)
        time_accessor = packer.accessor(seconds, gl.SCALAR, bounds=True)
        samplers, channels = [], []
        if shapes:
            weights = np.clip(take.weights[:, used], 0.0, 1.0).astype(np.float32).reshape(-1)
            samplers.append(gl.AnimationSampler(input=time_accessor, output=packer.accessor(weights, gl.SCALAR),
                                                interpolation=options.interpolation))
            channels.append(gl.AnimationChannel(sampler=0, target=gl.AnimationChannelTarget(node=2, path="weights")))
        rotation, translation = head_motion(rig)
        rotation = np.einsum("ij,fjk,lk->fil", turn, rotation, turn)        # C R C^T
        translation = translation @ linear.T
        quats = Rotation.from_matrix(rotation).as_quat().astype(np.float32)
        for f in range(1, len(quats)):              # the shorter way round, so LINEAR keys do not spin
            if np.dot(quats[f], quats[f - 1]) < 0:
                quats[f] = -quats[f]
        samplers.append(gl.AnimationSampler(input=time_accessor,
                                            output=packer.accessor(translation.astype(np.float32), gl.VEC3),
                                            interpolation="LINEAR"))
        channels.append(gl.AnimationChannel(sampler=len(samplers) - 1,
                                            target=gl.AnimationChannelTarget(node=1, path="translation")))
        samplers.append(gl.AnimationSampler(input=time_accessor, output=packer.accessor(quats, gl.VEC4),
                                            interpolation="LINEAR"))
        channels.append(gl.AnimationChannel(sampler=len(samplers) - 1,
                                            target=gl.AnimationChannelTarget(node=1, path="rotation")))
        doc.animations.append(gl.Animation(name=take.name, samplers=samplers, channels=channels))
    blob = packer.blob.getvalue()
    blob += b"\0" * ((-len(blob)) % 4)
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    return doc, blob, {"targets": len(shapes), "vertices": int(len(source)), "rig_vertices": int(len(rig.points)),
                       "frames": frames, "source_vertex": source}


def _material(doc: gl.GLTF2, packer: _Packer, rig: ExportRig) -> int:
    def texture(key: str, srgb: bool) -> int | None:
        if key not in rig.maps:
            return None
        pixels = rig.maps[key][..., :3] if key != "ao" else np.repeat(rig.maps[key][..., :1], 3, axis=-1)
        view = packer.view(_png(pixels, srgb))
        doc.images.append(gl.Image(bufferView=view, mimeType="image/png", name=key))
        if not doc.samplers:
            doc.samplers.append(gl.Sampler(magFilter=9729, minFilter=9987, wrapS=33071, wrapT=33071))
        doc.textures.append(gl.Texture(sampler=0, source=len(doc.images) - 1))
        return len(doc.textures) - 1

    diffuse, normal, ao = texture("diffuse", True), texture("normal", False), texture("ao", False)
    material = gl.Material(name="Skin", pbrMetallicRoughness=gl.PbrMetallicRoughness(
        baseColorTexture=gl.TextureInfo(index=diffuse) if diffuse is not None else None,
        metallicFactor=0.0, roughnessFactor=0.45))
    if normal is not None:
        material.normalTexture = gl.NormalMaterialTexture(index=normal)
    if ao is not None:
        material.occlusionTexture = gl.OcclusionTextureInfo(index=ao)
    doc.materials.append(material)
    return len(doc.materials) - 1


def export(actor: Path, out: Path, options: ExportOptions) -> ExportReport:
    if options.interpolation not in ("LINEAR", "STEP"):
        raise FaceRigError(f"gltf: interpolation must be LINEAR or STEP, not '{options.interpolation}'")
    stage = open_actor(actor)
    report = ExportReport(NAME)
    for take, path in per_take_outputs(stage, Path(out), options):
        path = prepare_output(path if path.suffix else path.with_suffix(SUFFIX), options.overwrite, "glTF binary")
        rig = read_export_rig(stage, Path(actor), take=take, animation=options.animation, maps=options.textures)
        doc, blob, info = build_gltf(rig, options)
        doc.set_binary_blob(blob)
        tmp = temporary_beside(path)
        try:
            if not doc.save_binary(str(tmp)):
                raise FaceRigError(f"{path}: could not be written")
            replace_output(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        report.outputs.append(str(path))
        report.bytes += path.stat().st_size
        report.take, report.frames, report.targets = (rig.take.name if rig.take else None), info["frames"], \
            info["targets"]
        report.figures = {"vertices": info["vertices"], "rig_vertices": info["rig_vertices"],
                          "bound_shapes": len(rig.shapes)}
        report.notes = list(rig.notes) + [f"{info['targets']} of the take's {len(rig.shapes)} blendshapes have a "
                                          "non-zero weight and are exported as morph targets"]
    return report
