"""A glTF 2.0 binary read back with numpy alone, from the specification (Khronos glTF 2.0, sections 3.6 Buffers,
3.7 Animations, 3.8 Morph targets), without the exporter's code: its JSON and binary chunks, every accessor
(dense or sparse), the animation's samplers, and a mesh's world-space positions at a time with its morph targets
and its nodes' animated transforms applied. The exporters' round trips measure the .glb against UsdSkel with it.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from facerig_usd.errors import FaceRigError

__all__ = ["Glb", "read_glb"]

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


@dataclass
class Glb:
    path: Path
    doc: dict
    blob: bytes

    def _view(self, index: int, offset: int, count: int, dtype: np.dtype, width: int) -> np.ndarray:
        view = self.doc["bufferViews"][index]
        start = view.get("byteOffset", 0) + offset
        item = np.dtype(dtype).itemsize * width
        stride = view.get("byteStride", item)
        if start + stride * (count - 1) + item > view.get("byteOffset", 0) + view["byteLength"] and count:
            raise FaceRigError(f"{self.path}: bufferView {index} is too short for its accessor")
        raw = np.frombuffer(self.blob, np.uint8, count=stride * (count - 1) + item if count else 0, offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (count, item), (stride, 1)) if count else raw.reshape(0, item)
        return rows.copy().view(dtype).reshape(count, width)

    def accessor(self, index: int) -> np.ndarray:
        """Accessor ``index`` as (count, width) floats, sparse substitutions applied, normalized ints scaled."""
        acc = self.doc["accessors"][index]
        dtype, width, count = _COMPONENTS[acc["componentType"]], _WIDTH[acc["type"]], acc["count"]
        if "bufferView" in acc:
            data = self._view(acc["bufferView"], acc.get("byteOffset", 0), count, dtype, width).astype(np.float64)
        else:
            data = np.zeros((count, width))
        sparse = acc.get("sparse")
        if sparse:
            ids = sparse["indices"]
            where = self._view(ids["bufferView"], ids.get("byteOffset", 0), sparse["count"],
                               _COMPONENTS[ids["componentType"]], 1)[:, 0].astype(np.int64)
            vals = sparse["values"]
            data[where] = self._view(vals["bufferView"], vals.get("byteOffset", 0), sparse["count"], dtype, width)
        if acc.get("normalized") and np.issubdtype(dtype, np.integer):
            data = np.maximum(data / np.iinfo(dtype).max, -1.0)
        return data

    def mesh_index(self, name: str) -> int:
        for i, mesh in enumerate(self.doc.get("meshes", [])):
            if mesh.get("name") == name:
                return i
        raise FaceRigError(f"{self.path}: no mesh named '{name}'")

    def _sample(self, sampler: dict, time: float) -> np.ndarray:
        times = self.accessor(sampler["input"])[:, 0]
        values = self.accessor(sampler["output"])
        values = values.reshape(len(times), -1)
        mode = sampler.get("interpolation", "LINEAR")
        if mode == "CUBICSPLINE":
            raise FaceRigError(f"{self.path}: CUBICSPLINE samplers are not read here")
        if time <= times[0]:
            return values[0]
        if time >= times[-1]:
            return values[-1]
        k = int(np.searchsorted(times, time, side="right")) - 1
        if mode == "STEP":
            return values[k]
        s = (time - times[k]) / (times[k + 1] - times[k])
        return (1 - s) * values[k] + s * values[k + 1]

    def animated(self, animation: int, time: float) -> dict[tuple[int, str], np.ndarray]:
        """{(node, path): value} of every channel of ``animation`` at ``time`` seconds (rotations slerped)."""
        anim = self.doc["animations"][animation]
        out = {}
        for channel in anim["channels"]:
            sampler = anim["samplers"][channel["sampler"]]
            key = (channel["target"]["node"], channel["target"]["path"])
            if key[1] == "rotation" and sampler.get("interpolation", "LINEAR") == "LINEAR":
                times = self.accessor(sampler["input"])[:, 0]
                quats = self.accessor(sampler["output"])
                t = float(np.clip(time, times[0], times[-1]))
                out[key] = Slerp(times, Rotation.from_quat(quats))(t).as_quat() if len(times) > 1 else quats[0]
            else:
                out[key] = self._sample(sampler, time)
        return out

    def world_points(self, mesh_name: str, time: float | None = None, animation: int = 0) -> np.ndarray:
        """(N, 3) positions of the mesh's first primitive at ``time`` seconds (None: the rest pose with the
        mesh's default weights), morph targets weighted and the node chain's transforms applied."""
        mesh_id = self.mesh_index(mesh_name)
        mesh = self.doc["meshes"][mesh_id]
        primitive = mesh["primitives"][0]
        points = self.accessor(primitive["attributes"]["POSITION"])
        values = self.animated(animation, time) if time is not None and self.doc.get("animations") else {}
        nodes = self.doc["nodes"]
        node = next(i for i, n in enumerate(nodes) if n.get("mesh") == mesh_id)
        weights = values.get((node, "weights"), np.asarray(nodes[node].get("weights", mesh.get("weights", [])),
                                                            np.float64))
        for w, target in zip(weights, primitive.get("targets", [])):
            if w != 0.0:
                points = points + w * self.accessor(target["POSITION"])
        parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
        chain = [node]
        while chain[-1] in parent:
            chain.append(parent[chain[-1]])
        for i in chain:                     # the node's own transform first, then its parents'
            matrix = self._local(i, values)
            points = points @ matrix[:3, :3].T + matrix[:3, 3]
        return points

    def _local(self, i: int, values: dict) -> np.ndarray:
        node = self.doc["nodes"][i]
        if "matrix" in node:
            return np.asarray(node["matrix"], np.float64).reshape(4, 4).T    # column-major
        t = values.get((i, "translation"), np.asarray(node.get("translation", [0, 0, 0]), np.float64))
        r = values.get((i, "rotation"), np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64))
        s = values.get((i, "scale"), np.asarray(node.get("scale", [1, 1, 1]), np.float64))
        out = np.eye(4)
        out[:3, :3] = Rotation.from_quat(r).as_matrix() * s
        out[:3, 3] = t
        return out


def read_glb(path: Path | str) -> Glb:
    """The .glb's JSON chunk and binary chunk (glTF 2.0, 4.4 Binary glTF Layout)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise FaceRigError(f"{path}: not a binary glTF (no 'glTF' magic)")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2 or length != len(data):
        raise FaceRigError(f"{path}: glTF version {version}, length {length} of {len(data)} bytes")
    offset, doc, blob = 12, None, b""
    while offset < length:
        chunk_length, chunk_type = struct.unpack_from("<II", data, offset)
        body = data[offset + 8: offset + 8 + chunk_length]
        if chunk_type == 0x4E4F534A:
            doc = json.loads(body)
        elif chunk_type == 0x004E4942:
            blob = body
        offset += 8 + chunk_length
    if doc is None:
        raise FaceRigError(f"{path}: no JSON chunk")
    return Glb(path, doc, blob)
