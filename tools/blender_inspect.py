"""Import a posable asset into Blender (``bpy`` as a Python module) and report what Blender made of it.

Run with the Blender venv's Python (``make blender`` creates ``.venv-blender``; bpy pins its own numpy, so it
cannot share posable's venv)::

    .venv-blender/bin/python tools/blender_inspect.py ASSET.usda REPORT.json [--variant POSE] [--render PNG]

The report (JSON): ``armatures`` {name: [bone names]}, ``meshes`` {name: {vertices, modifiers, subdivision,
armature, materials: [{name, displacement_images}], points_file}}; the render mesh's local vertex coordinates are
written beside the report as ``<mesh>.npy`` (float32, USD's points before Blender's Y-up to Z-up object
rotation) so the caller compares them with its own. ``--render PNG`` renders one frame with Cycles on the CPU.
Blender reads the variant selection authored in the asset; ``--variant POSE`` selects another through a small
layer beside the report that references the asset (the asset is never edited).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import bpy
import numpy as np


def _displacement_images(material: bpy.types.Material) -> list[str]:
    """Image paths that reach the material output's Displacement socket."""
    if material.node_tree is None:
        return []
    out = [n for n in material.node_tree.nodes if n.type == "OUTPUT_MATERIAL"]
    images: list[str] = []
    seen: set[str] = set()

    def walk(node: bpy.types.Node) -> None:
        if node.name in seen:
            return
        seen.add(node.name)
        if node.type == "TEX_IMAGE" and node.image is not None:
            images.append(bpy.path.abspath(node.image.filepath))
        for socket in node.inputs:
            for link in socket.links:
                walk(link.from_node)

    for node in out:
        for link in node.inputs["Displacement"].links:
            walk(link.from_node)
    return images


def _render(path: Path, target: bpy.types.Object) -> None:
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.render.resolution_x, scene.render.resolution_y = 1000, 560
    scene.render.filepath = str(path)
    lo = np.min([target.matrix_world @ v.co for v in target.data.vertices], axis=0)
    hi = np.max([target.matrix_world @ v.co for v in target.data.vertices], axis=0)
    centre, size = (lo + hi) / 2, float(np.max(hi - lo))
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(camera)
    # Blender is Z-up and the body faces -Y; a 50 mm lens sees about 1.4 widths at a distance of one width.
    camera.location = (centre[0], centre[1] - 1.6 * size, centre[2])
    camera.rotation_euler = (math.pi / 2, 0.0, 0.0)
    scene.camera = camera
    world = bpy.data.worlds.new("world")
    world.color = (0.18, 0.19, 0.21)
    scene.world = world
    for offset, energy in (((-1.0, -2.0, 1.5), 600.0), ((1.5, -1.0, 0.5), 250.0)):
        light = bpy.data.objects.new("light", bpy.data.lights.new("light", "POINT"))
        light.data.energy = energy
        light.location = tuple(centre + np.array(offset) * size)
        scene.collection.objects.link(light)
    bpy.ops.render.render(write_still=True)


def main(argv: list[str]) -> int:
    asset, report_path = Path(argv[0]), Path(argv[1])
    render = Path(argv[argv.index("--render") + 1]) if "--render" in argv else None
    if "--variant" in argv:
        variant = argv[argv.index("--variant") + 1]
        view = report_path.with_name("view.usda")
        view.write_text(f'#usda 1.0\n(\n    defaultPrim = "Body"\n    metersPerUnit = 1\n    upAxis = "Y"\n)\n\n'
                        f'def "Body" (\n    references = @{asset.resolve()}@\n'
                        f'    variants = {{\n        string pose = "{variant}"\n    }}\n)\n{{\n}}\n')
        asset = view
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=str(asset), import_subdivision=True, import_skeletons=True,
                          import_usd_preview=True, import_proxy=True, import_render=True, import_guide=False)
    report: dict = {"blender": bpy.app.version_string, "armatures": {}, "meshes": {}}
    for obj in bpy.data.objects:
        if obj.type == "ARMATURE":
            report["armatures"][obj.name] = [b.name for b in obj.data.bones]
        elif obj.type == "MESH":
            mods = [m.type for m in obj.modifiers]
            armature = next((m.object.name for m in obj.modifiers if m.type == "ARMATURE" and m.object), None)
            points = np.array([v.co[:] for v in obj.data.vertices], dtype=np.float32)
            points_file = report_path.with_name(f"{obj.name}.npy")
            np.save(points_file, points)
            report["meshes"][obj.name] = {
                "vertices": len(obj.data.vertices), "modifiers": mods, "armature": armature,
                "materials": [{"name": m.name, "displacement_images": _displacement_images(m)}
                              for m in obj.data.materials if m is not None],
                "points_file": str(points_file),
            }
    report_path.write_text(json.dumps(report, indent=1, sort_keys=True))
    if render is not None:
        meshes = [o for o in bpy.data.objects if o.type == "MESH" and len(o.data.vertices) > 1000]
        for obj in bpy.data.objects:  # show the render surface only
            if obj.type == "MESH" and obj not in meshes[:1]:
                obj.hide_render = True
        _render(render, meshes[0])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
