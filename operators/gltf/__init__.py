"""glTF export of the lightmaps (issue 14, docs/gltf.md): with the add-on registered,
Blender's own exporter ``bpy.ops.export_scene.gltf`` writes every baked object's lightmap
UV layer as ``TEXCOORD_1`` and its lightmap as the material extension ``MOZ_lightmap``.

``export.glTF2ExportUserExtension`` is the hook (the package's ``__init__`` re-exports it,
where the exporter looks); ``encoding`` is the image format (16-bit linear PNG, scaled);
this module registers the export option (``Scene.photon_gather_gltf.lightmaps``, drawn in
the exporter's panel) and makes the package discoverable by the exporter.
"""
import sys

import bpy
from bpy.props import BoolProperty, PointerProperty

from .export import glTF2ExportUserExtension  # noqa: F401  (re-exported by the package)

# The add-on's top package: 'photon_gather' or 'bl_ext.<repo>.photon_gather'.
_PACKAGE = __name__.rsplit(".", 2)[0]
_PANEL_KEY = "Photon Gather Lightmaps"
_added_addon_entry = False


class PhotonGatherGltfSettings(bpy.types.PropertyGroup):
    lightmaps: BoolProperty(
        name="Photon Gather Lightmaps",
        description=("Write baked lightmaps as MOZ_lightmap (lightmap UV layer as TEXCOORD_1, "
                     "16-bit PNG, scale in 'intensity'); off: the export is as without "
                     "Photon Gather"),
        default=True)


def draw_export(context, layout):
    """The option in the exporter's panel (io_scene_gltf2's ``exporter_extension_layout_draw``)."""
    props = getattr(context.scene, "photon_gather_gltf", None)
    if props is None:
        return
    header, body = layout.panel("PHOTON_GATHER_gltf_export", default_closed=False)
    header.use_property_split = False
    header.prop(props, "lightmaps")
    if body is not None:
        body.label(text="Lightmap UV as TEXCOORD_1, MOZ_lightmap")


def ensure_discoverable():
    """Name the package in ``bpy.context.preferences.addons`` if Blender has not (a script
    or the tests loaded it with importlib): the exporter only looks there for
    ``glTF2ExportUserExtension``. An installed, enabled add-on is named there already.
    Returns True if this call added the entry."""
    global _added_addon_entry
    addons = bpy.context.preferences.addons
    if _PACKAGE in addons.keys() or _PACKAGE not in sys.modules:
        return False
    addons.new().module = _PACKAGE
    _added_addon_entry = True
    return True


@bpy.app.handlers.persistent
def _after_factory_preferences(*_args):
    # read_factory_settings() resets the preferences (and their add-on list) but keeps the
    # registered classes: name the package again so exports still find the hook.
    if hasattr(bpy.types.Scene, "photon_gather_gltf") and _added_addon_entry:
        ensure_discoverable()


def _exporter_panels():
    """io_scene_gltf2's registry of add-on panels drawn in its export dialog (as in the
    exporter's own example add-on); None where the exporter is not there."""
    try:
        import io_scene_gltf2
    except ImportError:
        return None
    return getattr(io_scene_gltf2, "exporter_extension_layout_draw", None)


def register():
    bpy.utils.register_class(PhotonGatherGltfSettings)
    bpy.types.Scene.photon_gather_gltf = PointerProperty(type=PhotonGatherGltfSettings)
    panels = _exporter_panels()
    if panels is not None:
        panels[_PANEL_KEY] = draw_export
    ensure_discoverable()
    handlers = bpy.app.handlers.load_factory_preferences_post
    if _after_factory_preferences not in handlers:
        handlers.append(_after_factory_preferences)


def unregister():
    global _added_addon_entry
    handlers = bpy.app.handlers.load_factory_preferences_post
    if _after_factory_preferences in handlers:
        handlers.remove(_after_factory_preferences)
    if _added_addon_entry:
        addons = bpy.context.preferences.addons
        entry = addons.get(_PACKAGE)
        if entry is not None:
            addons.remove(entry)
        _added_addon_entry = False
    panels = _exporter_panels()
    if panels is not None:
        panels.pop(_PANEL_KEY, None)
    del bpy.types.Scene.photon_gather_gltf
    bpy.utils.unregister_class(PhotonGatherGltfSettings)
