"""Run inside Blender's Python (``bpy``): import a USD or glTF file with Blender's own importer and report what
arrived, as JSON on the last line of stdout and the evaluated vertex positions in an .npz.

    python blender_probe.py REQUEST.json

REQUEST: {"file": ..., "kind": "usd" | "gltf", "frames": [scene frames], "mesh": object name, "npz": out path,
"fps": the scene's fps before the import (optional)}.
The report: the scene's frame range and fps, every mesh object with its vertex count and shape keys, and for the
named mesh each shape key's keyed frames (Blender 5 keeps them in the action's channelbag) and its values there.
"""
import json
import sys

import bpy
import numpy as np
from bpy_extras import anim_utils


def shape_key_curves(key) -> dict:
    """{shape key name: [(frame, value), ...]} from the shape keys' action, through its slot's channelbag."""
    animation = key.animation_data
    if animation is None or animation.action is None:
        return {}
    channelbag = anim_utils.action_get_channelbag_for_slot(animation.action, animation.action_slot)
    curves = channelbag.fcurves if channelbag is not None else []
    out = {}
    for curve in curves:
        if curve.data_path.startswith('key_blocks["') and curve.data_path.endswith('"].value'):
            name = curve.data_path[len('key_blocks["'):-len('"].value')]
            out[name] = [(float(p.co[0]), float(p.co[1])) for p in curve.keyframe_points]
    return out


def evaluated_points(obj, frame: int) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    points = np.empty(len(mesh.vertices) * 3, np.float64)
    mesh.vertices.foreach_get("co", points)
    matrix = np.array(evaluated.matrix_world, np.float64)
    evaluated.to_mesh_clear()
    points = points.reshape(-1, 3)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def main() -> None:
    request = json.loads(open(sys.argv[1]).read())
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if request.get("fps"):       # Blender's glTF importer keys seconds at the scene's fps (24 unless set)
        bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = int(round(request["fps"])), 1.0
    if request["kind"] == "usd":
        result = bpy.ops.wm.usd_import(filepath=request["file"])
    else:
        result = bpy.ops.import_scene.gltf(filepath=request["file"])
    scene = bpy.context.scene
    report = {"result": sorted(result), "frame_start": scene.frame_start, "frame_end": scene.frame_end,
              "fps": scene.render.fps / scene.render.fps_base, "meshes": {}, "armatures": []}
    for obj in bpy.data.objects:
        if obj.type == "ARMATURE":
            report["armatures"].append(obj.name)
        if obj.type != "MESH":
            continue
        keys = obj.data.shape_keys
        report["meshes"][obj.name] = {
            "vertices": len(obj.data.vertices),
            "shape_keys": [k.name for k in keys.key_blocks[1:]] if keys else [],
            "modifiers": [m.type for m in obj.modifiers],
        }
    target = bpy.data.objects.get(request["mesh"])
    if target is not None and target.type == "MESH":
        keys = target.data.shape_keys
        report["curves"] = shape_key_curves(keys) if keys else {}
        points = {f"frame_{f}": evaluated_points(target, f) for f in request["frames"]}
        np.savez(request["npz"], **points)
    print("FACERIG-PROBE " + json.dumps(report))


main()
