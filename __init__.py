"""Photon Gather: bakes global illumination into lightmaps with the photon-map gather of
Czuczor, Szirmay-Kalos, Szecsi and Neumann, "Photon Map Gathering on the GPU" (2005).

The package has three rings: the engine, ``engine/`` (the CPU stages: numpy, never bpy)
with ``gpu_passes/`` (the GL passes in moderngl and their numpy references, never bpy),
``operators/`` (the Blender adapter and the operators) and ``ui/`` (the N-panel).
"""
import bpy

from .operators import properties, unwrap, bake, clear, batch, preview
from .ui import panel
from .operators import gltf
from .operators.gltf import glTF2ExportUserExtension  # noqa: F401  io_scene_gltf2 looks here

_modules = (properties, unwrap, bake, clear, preview, panel)


def register():
    for module in _modules:
        module.register()
    batch.register()
    gltf.register()


def unregister():
    gltf.unregister()
    batch.unregister()
    for module in reversed(_modules):
        module.unregister()
    from .gpu_passes import gl_context
    gl_context.release()
