"""Open a stage of `isotrack track --mesh-format usd` in Blender and compare it with the tracks.

Needs Blender's Python module in its own environment (it pins its own
Python and numpy), e.g. ``python3.11 -m venv bl && bl/bin/pip install
"bpy==4.2.*"``; then

    bl/bin/python benchmarks/blender_usd_check.py usd/frames.usd tracks.npz [render.png]

prints what Blender's USD importer made of the stage (frame range, frame
rate, modifiers, UV maps, attributes, material images), the largest
distance between Blender's evaluated vertices and the tracked positions
(turned upright: (x, y, z) -> (x, -z, y)) at the first and last frame, and,
with a third argument, renders both frames with Cycles on the CPU.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main(stage: str, tracks: str, render: str | None = None) -> None:
    import bpy
    import mathutils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    bpy.ops.wm.usd_import(filepath=stage, set_frame_range=True, import_usd_preview=True)
    print(f"Blender {bpy.app.version_string}: import {time.perf_counter() - t0:.2f} s")
    sc = bpy.context.scene
    print(f"frames {sc.frame_start}-{sc.frame_end} at {sc.render.fps} fps")
    obj = next(o for o in sc.objects if o.type == "MESH")
    print("modifiers", [m.type for m in obj.modifiers], "UV maps",
          [u.name for u in obj.data.uv_layers], "attributes",
          [a.name for a in obj.data.attributes if not a.name.startswith(".")])
    for slot in obj.material_slots:
        if slot.material is not None:
            print("material", slot.material.name, "images",
                  [n.image.name for n in slot.material.node_tree.nodes
                   if n.type == "TEX_IMAGE" and n.image])
    pos = np.load(tracks)["positions"]
    for k in (sc.frame_start, sc.frame_end):
        sc.frame_set(k)
        ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        me = ev.to_mesh()
        co = np.empty(3 * len(me.vertices))
        me.vertices.foreach_get("co", co)
        m = np.array(ev.matrix_world)
        world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
        p = pos[k]
        want = np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)
        print(f"frame {k}: {len(world)} vertices, {len(me.polygons)} faces, "
              f"max |Blender - tracked| = {np.abs(world - want).max():.1e}")
        ev.to_mesh_clear()
    if render:
        lo, hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)
        c = (lo + hi) / 2
        centre = mathutils.Vector((c[0], -c[2], c[1]))
        cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
        sc.collection.objects.link(cam)
        sc.camera = cam
        cam.location = centre + float(np.linalg.norm(hi - lo)) * mathutils.Vector((1.6, 0.8, 0.6))
        cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
        sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
        sun.data.energy = 4
        sun.rotation_euler = cam.rotation_euler
        sc.collection.objects.link(sun)
        sc.world = bpy.data.worlds.new("world")
        sc.render.engine = "CYCLES"
        sc.cycles.samples = 8
        sc.render.resolution_x, sc.render.resolution_y = 480, 360
        stem = render.removesuffix(".png")
        for k in (sc.frame_start, sc.frame_end):
            sc.frame_set(k)
            sc.render.filepath = f"{stem}_{k}.png"
            bpy.ops.render.render(write_still=True)


if __name__ == "__main__":
    main(*sys.argv[1:4])
