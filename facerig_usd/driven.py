"""Occlusion maps that the rig's joints drive, as the talk does for the eyes and the teeth ("Compress all 70
maps with PCA", "Drive using Y of eye joints", "Drive with Y of mouth joints"): plain functions on numpy arrays
and the reading and writing of such a basis on the actor stage, shared by ``facerig eyes`` and
``facerig teeth``.

- :func:`pca_about_neutral`: the shapes' maps minus the neutral's, their leading principal components by
  numpy's SVD (Eckart-Young: the best rank-k approximation), and each shape's weights on them.
- :func:`fit_driver`: the linear map from joints' Y offsets to the PCA weights, fitted by ridge regression over
  the shapes (every shape is one sample: its joints' offsets, which FaceRigShapeJointsAPI stores, and its map's
  weights). A frame's AO is then a function of its joints, whatever moved them: the solved shapes or joint
  animation ("Ignore blendshapes for eyelids and lips; just use joint animation").
- :func:`write_driven_basis` and :func:`read_driven_basis`: the basis as a FaceRigPCABasis with
  ``driverJoints`` and ``driverMatrix`` and its half-float EXRs, four components an RGBA image.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from facerig_usd.actor import RIG_MESH, SKELETON, neutral_scan_name, read_shapes, scan_prims
from facerig_usd.errors import FaceRigError
from facerig_usd.files import read_image, write_image

__all__ = ["rig_shapes", "pca_about_neutral", "fit_driver", "drive", "rebuild", "held_out_errors", "shape_joint_offsets",
           "DrivenBasis", "write_basis_files", "author_driven_basis", "read_driven_basis", "driver_of",
           "author_vertex_basis", "read_vertex_basis"]


def pca_about_neutral(maps: np.ndarray, neutral: int, components: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """PCA of (S, T) maps about the neutral's (row ``neutral``, the talk's mean): (T,) mean, (K, T) unit
    components, (S, K) every shape's weights and the fraction of the variance about the mean they capture."""
    maps = np.asarray(maps, np.float64)
    mean = maps[neutral]
    data = maps - mean
    _, values, vectors = np.linalg.svd(data, full_matrices=False)
    keep = int(min(components, np.count_nonzero(values > 1e-12 * max(values.max(initial=0.0), 1e-300))))
    basis = vectors[:keep]
    total = float((values ** 2).sum())
    captured = float((values[:keep] ** 2).sum() / total) if total > 0 else 1.0
    return mean, basis, data @ basis.T, captured


def fit_driver(y_offsets: np.ndarray, weights: np.ndarray, ridge: float | None = None) -> tuple[np.ndarray, float]:
    """(K, J) the linear map from (S, J) joint Y offsets to (S, K) PCA weights, and the ridge it used.

    No constant: the neutral's joints are at rest and its weights zero (the mean is its map), so a frame at rest
    gets the neutral's AO. Ridge regression (Hoerl and Kennard 1970), since a rig has about as many joints near
    an eye or the mouth as expressions: the penalty, relative to the offsets' mean energy, is the one of a log
    grid (1e-6 to 1e3) with the least leave-one-out error, computed in closed form from the hat matrix (Allen's
    PRESS, 1974); ``ridge`` fixes it instead. A large penalty tends to the neutral's AO, so the chosen map
    predicts a left-out shape no worse than no change does, as far as the grid resolves it."""
    x = np.asarray(y_offsets, np.float64)
    y = np.asarray(weights, np.float64)
    gram = x.T @ x
    scale = max(float(np.trace(gram)) / max(len(gram), 1), 1e-300)
    candidates = [ridge] if ridge is not None else list(10.0 ** np.arange(-6.0, 3.5, 0.5))
    best = None
    for value in candidates:
        inverse = np.linalg.inv(gram + value * scale * np.eye(len(gram)))
        leverage = np.einsum("ij,jk,ik->i", x, inverse, x)
        residual = (y - x @ (inverse @ (x.T @ y))) / np.maximum(1.0 - leverage, 1e-9)[:, None]
        press = float((residual ** 2).sum())
        if best is None or press < best[0]:
            best = (press, value, (inverse @ (x.T @ y)).T)
    return best[2], float(best[1])


def drive(matrix: np.ndarray, y_offsets: np.ndarray) -> np.ndarray:
    """(..., K) the PCA weights of (..., J) joint Y offsets through a :func:`fit_driver` map."""
    return np.asarray(y_offsets, np.float64) @ np.asarray(matrix, np.float64).T


def rebuild(mean: np.ndarray, components: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The (H, W) AO map of PCA ``weights`` (K,): the (H, W) mean plus the weighted (K, H, W) components, in
    [0, 1]."""
    return np.clip(mean + np.tensordot(np.asarray(weights, np.float64), components, axes=1), 0.0, 1.0)


def held_out_errors(maps: np.ndarray, y_offsets: np.ndarray, components: int,
                    where: np.ndarray | None = None) -> np.ndarray:
    """(S - 1,) every shape but the neutral (row 0) left out in turn: the RMS error of its (S, T) map as the PCA
    and driver fitted to the other shapes predict it from its joints alone (what a frame between the scans
    gets), over the texels ``where`` (all by default)."""
    where = np.ones(maps.shape[1], bool) if where is None else np.asarray(where, bool)
    errors = []
    for s in range(1, len(maps)):
        keep = np.flatnonzero(np.arange(len(maps)) != s)
        mean, basis, weights, _ = pca_about_neutral(maps[keep], 0, components)
        matrix, _ = fit_driver(y_offsets[keep], weights)
        predicted = mean + drive(matrix, y_offsets[s]) @ basis
        errors.append(float(np.sqrt(((predicted - maps[s])[where] ** 2).mean())))
    return np.asarray(errors)


def rig_shapes(stage: Usd.Stage, actor_dir: Path) -> tuple[dict[str, np.ndarray], list[str]]:
    """The rig's shapes by name, as its blendshapes define them (an edit of the neutral included), and their
    order: the neutral scan's name first (the rig mesh's points, the PCA's mean), the blendshapes sorted."""
    neutral = neutral_scan_name(scan_prims(stage))
    try:
        base, shapes = read_shapes(stage)
    except FaceRigError:
        raise FaceRigError(f"{actor_dir}: no aligned neutral (run `facerig align` first)") from None
    if neutral is None:
        raise FaceRigError(f"{actor_dir}: no neutral scan (run `facerig ingest` first)")
    return {neutral: base, **shapes}, [neutral] + sorted(shapes)


def shape_joint_offsets(stage: Usd.Stage, shapes: list[str], neutral: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The skeleton's joints, their rest positions (J, 3) and every shape's joint offsets (S, J, 3)."""
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON))
    if not skeleton:
        raise FaceRigError(f"{SKELETON}: no skeleton (run `facerig align`: it writes the joint rig)")
    joints = [str(j) for j in skeleton.GetJointsAttr().Get()]
    rest = np.array([np.asarray(m.ExtractTranslation()) for m in skeleton.GetRestTransformsAttr().Get()])
    offsets = np.zeros((len(shapes), len(joints), 3))
    for s, name in enumerate(shapes):
        if name == neutral:
            continue
        prim = stage.GetPrimAtPath(f"{RIG_MESH}/{name}")
        values = prim.GetAttribute("faceRig:shape:jointOffsets").Get() if prim else None
        if values is None or len(values) != len(joints):
            raise FaceRigError(f"{RIG_MESH}/{name}: blendshape '{name}' has no joint offsets for the skeleton's "
                               f"{len(joints)} joints (rerun `facerig align`)")
        offsets[s] = np.asarray(values, np.float64)
    return joints, rest, offsets


class DrivenBasis:
    """A fitted, driven basis of (S, H, W) ``maps``: what :func:`write_basis_files` and
    :func:`author_driven_basis` store."""

    def __init__(self, shapes: list[str], maps: np.ndarray, y_offsets: np.ndarray, components: int,
                 joint_names: list[str], stored: type = np.float16) -> None:
        self.shapes = list(shapes)
        self.maps = np.asarray(maps, np.float32)
        flat = self.maps.reshape(len(shapes), -1)
        self.mean, self.basis, self.weights, self.captured = pca_about_neutral(flat, 0, components)
        self.matrix, self.ridge = fit_driver(y_offsets, self.weights)
        self.joint_names = list(joint_names)
        # the errors of what is stored: the mean and the components as the files hold them (``stored``: half
        # float in the EXRs, single in per-vertex arrays)
        rebuilt = self.mean.astype(stored) + self.weights @ self.basis.astype(stored).astype(np.float64)
        self.shape_errors = np.sqrt(((rebuilt - flat) ** 2).mean(1))
        driven = self.mean + drive(self.matrix, y_offsets) @ self.basis
        self.driven_errors = np.sqrt(((driven - flat) ** 2).mean(1))
        self.held_out = held_out_errors(flat, y_offsets, components)

    def summary(self) -> dict:
        maps = self.maps
        return {"shapes": self.shapes, "components": int(len(self.basis)), "captured_energy": self.captured,
                "driver_joints": self.joint_names, "driver_ridge": self.ridge,
                "ao_mean": {name: float(maps[s].mean()) for s, name in enumerate(self.shapes)},
                "pca_rms": float(np.sqrt((self.shape_errors ** 2).mean())),
                "driven_rms": float(np.sqrt((self.driven_errors ** 2).mean())),
                "driven_rms_per_shape": dict(zip(self.shapes, map(float, self.driven_errors))),
                "held_out_rms_per_shape": dict(zip(self.shapes[1:], map(float, self.held_out))),
                "held_out_rms": float(np.sqrt((self.held_out ** 2).mean())) if len(self.held_out) else float("nan"),
                "unchanged_rms": float(np.sqrt(((maps[1:] - maps[0]) ** 2).mean())) if len(maps) > 1 else 0.0}


def write_basis_files(folder: Path, basis: DrivenBasis) -> None:
    """``shapes/<shape>.exr`` (every shape's map), ``mean.exr`` and ``pca_<i>.exr`` (four components an RGBA
    image), half float, into ``folder``."""
    height, width = basis.maps.shape[1:]
    (folder / "shapes").mkdir()
    for s, name in enumerate(basis.shapes):
        write_image(folder / "shapes" / f"{name}.exr", basis.maps[s][..., None], half=True, channel_names=["Y"])
    write_image(folder / "mean.exr", basis.mean.reshape(height, width, 1).astype(np.float32), half=True,
                channel_names=["Y"])
    for i in range(0, len(basis.basis), 4):
        block = np.zeros((height, width, 4), np.float32)
        for c, component in enumerate(basis.basis[i:i + 4]):
            block[..., c] = component.reshape(height, width)
        write_image(folder / f"pca_{i // 4}.exr", block, half=True)


def author_driven_basis(out: Usd.Stage, path: str, channel: str, region: str, folder: str,
                        basis: DrivenBasis) -> Usd.Prim:
    """``path`` as a FaceRigPCABasis of ``channel``, one region named ``region`` (the whole map), its textures
    at ``folder`` (relative to the layer) as :func:`write_basis_files` writes them."""
    prim = _define_basis(out, path, channel, region, basis)
    count = len(basis.basis)
    height, width = basis.maps.shape[1:]
    prim.GetAttribute("meanTexture").Set(Sdf.AssetPath(f"{folder}/mean.exr"))
    prim.GetAttribute("basisTextures").Set(Sdf.AssetPathArray(
        [f"{folder}/pca_{i}.exr" for i in range((count + 3) // 4)]))
    prim.GetAttribute("componentsPerTexture").Set(4)
    prim.GetAttribute("encoding").Set("rgba16f")
    prim.GetAttribute("resolution").Set(Gf.Vec2i(width, height))
    return prim


def author_vertex_basis(out: Usd.Stage, path: str, channel: str, meshes: list[str], basis: DrivenBasis) -> Usd.Prim:
    """``path`` as a FaceRigPCABasis of ``channel`` stored per vertex (storage "vertex") of ``meshes`` in order:
    ``basis.maps`` are (S, 1, V), V their vertices together."""
    prim = _define_basis(out, path, channel, "vertices", basis)
    prim.GetAttribute("storage").Set("vertex")
    prim.GetRelationship("vertexMeshes").SetTargets([Sdf.Path(m) for m in meshes])
    prim.GetAttribute("vertexMean").Set(Vt.FloatArray.FromNumpy(basis.mean.astype(np.float32)))
    prim.GetAttribute("vertexBasis").Set(Vt.FloatArray.FromNumpy(basis.basis.reshape(-1).astype(np.float32)))
    prim.GetAttribute("encoding").Set("rgba32f")
    return prim


def read_vertex_basis(prim: Usd.Prim) -> tuple[np.ndarray, np.ndarray]:
    """(V,) mean and (K, V) components of a basis that :func:`author_vertex_basis` wrote."""
    count = int(prim.GetAttribute("componentCount").Get() or 0)
    mean = np.asarray(prim.GetAttribute("vertexMean").Get() or [], np.float64)
    components = np.asarray(prim.GetAttribute("vertexBasis").Get() or [], np.float64)
    if len(components) != count * len(mean):
        raise FaceRigError(f"{prim.GetPath()}: vertexBasis has {len(components)} values, not componentCount "
                           f"{count} x {len(mean)} vertices (rerun the stage that wrote it)")
    return mean, components.reshape(count, len(mean))


def _define_basis(out: Usd.Stage, path: str, channel: str, region: str, basis: DrivenBasis) -> Usd.Prim:
    UsdGeom.Scope.Define(out, str(Sdf.Path(path).GetParentPath()))
    prim = out.DefinePrim(path, "FaceRigPCABasis")
    count = len(basis.basis)
    prim.GetAttribute("channel").Set(channel)
    prim.GetAttribute("componentCount").Set(count)
    prim.GetAttribute("sampleChannels").Set(1)
    prim.GetAttribute("regionCount").Set(1)
    prim.GetAttribute("regionNames").Set([region])
    prim.GetAttribute("regionComponentCounts").Set(Vt.IntArray([count]))
    prim.GetAttribute("quantizeScale").Set(Vt.FloatArray([1.0] * count))
    prim.GetAttribute("quantizeBias").Set(Vt.FloatArray([0.0] * count))
    prim.GetAttribute("capturedEnergy").Set(float(basis.captured))
    prim.GetAttribute("shapeNames").Set(basis.shapes)
    prim.GetAttribute("shapeWeights").Set(Vt.FloatArray.FromNumpy(basis.weights.reshape(-1).astype(np.float32)))
    prim.GetAttribute("shapeErrors").Set(Vt.FloatArray.FromNumpy(basis.shape_errors.astype(np.float32)))
    prim.GetAttribute("driverJoints").Set(basis.joint_names)
    prim.GetAttribute("driverMatrix").Set(Vt.FloatArray.FromNumpy(basis.matrix.reshape(-1).astype(np.float32)))
    return prim


def read_driven_basis(prim: Usd.Prim) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) mean and (K, H, W) components of a FaceRigPCABasis that :func:`author_driven_basis` wrote."""
    import OpenImageIO as oiio

    count = int(prim.GetAttribute("componentCount").Get() or 0)
    mean_asset = prim.GetAttribute("meanTexture").Get()
    mean = read_image(mean_asset.resolvedPath or mean_asset.path, f"{prim.GetPath()} meanTexture")[..., 0]
    components = np.zeros((count,) + mean.shape)
    for i, asset in enumerate(prim.GetAttribute("basisTextures").Get() or []):
        pixels = oiio.ImageBuf(asset.resolvedPath or asset.path).get_pixels(oiio.FLOAT)
        if pixels is None or pixels.ndim != 3 or pixels.shape[:2] != mean.shape:
            raise FaceRigError(f"{prim.GetPath()}: basis texture @{asset.path}@ is missing or not "
                               f"{mean.shape[1]}x{mean.shape[0]}")
        for c in range(min(4, count - 4 * i, pixels.shape[2])):
            components[4 * i + c] = pixels[..., c]
    return mean.astype(np.float64), components


def driver_of(prim: Usd.Prim, components: int) -> tuple[list[str], np.ndarray]:
    """The basis's driving joints and its (K, J) driver matrix, checked against its component count."""
    drivers = [str(j) for j in prim.GetAttribute("driverJoints").Get() or []]
    matrix = np.asarray(prim.GetAttribute("driverMatrix").Get() or [], np.float64)
    if len(matrix) != components * len(drivers):
        raise FaceRigError(f"{prim.GetPath()}: driverMatrix has {len(matrix)} values, not {components} x "
                           f"{len(drivers)} (componentCount x driverJoints)")
    return drivers, matrix.reshape(components, len(drivers)) if drivers else matrix.reshape(components, 0)
