"""The extension itself: manifest, register/unregister round trip, the engine ring free of
bpy, settings validation."""
import pathlib
import subprocess
import sys
import tomllib

import bpy
import pytest

import photon_gather
from photon_gather.engine.errors import BakeError
from photon_gather.engine.settings import BakeSettings
from photon_gather.ui import panel

ROOT = pathlib.Path(photon_gather.__file__).resolve().parent


def test_manifest_names_the_extension():
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert manifest["id"] == "photon_gather"
    assert manifest["blender_version_min"] == "4.2.0"
    assert manifest["type"] == "add-on"


def _registered_names():
    return {
        "operators": {name for name in ("bake", "unwrap", "clear")
                      if hasattr(bpy.types, f"PHOTON_GATHER_OT_{name}")},
        "panel": hasattr(bpy.types, "PHOTON_GATHER_PT_bake"),
        "scene_prop": hasattr(bpy.types.Scene, "photon_gather"),
        "object_prop": hasattr(bpy.types.Object, "photon_gather"),
    }


def _registered_panels():
    """The sidebar's panels (the main one and its sub-panels) Blender knows now."""
    return {cls.bl_idname for cls in panel.classes if hasattr(bpy.types, cls.bl_idname)}


def test_register_unregister_register_round_trip():
    if hasattr(bpy.types.Scene, "photon_gather"):  # another test module registered it
        photon_gather.unregister()
    photon_gather.register()
    try:
        on = _registered_names()
        assert on == {"operators": {"bake", "unwrap", "clear"}, "panel": True,
                      "scene_prop": True, "object_prop": True}
        assert _registered_panels() == {cls.bl_idname for cls in panel.classes}
        assert bpy.context.scene.photon_gather.uv_map == "PhotonLightmap"
        photon_gather.unregister()
        off = _registered_names()
        assert off == {"operators": set(), "panel": False, "scene_prop": False,
                       "object_prop": False}
        assert _registered_panels() == set()  # the sub-panels too
        photon_gather.register()
        assert _registered_names() == on
        assert _registered_panels() == {cls.bl_idname for cls in panel.classes}
    finally:
        photon_gather.unregister()


def test_engine_never_imports_bpy():
    """Import every engine module in a fresh interpreter with the package stubbed (so the
    root __init__, which imports bpy, does not run) and check bpy was never loaded."""
    code = f"""
import importlib, pkgutil, sys, types
pkg = types.ModuleType('photon_gather'); pkg.__path__ = [{str(ROOT)!r}]
sys.modules['photon_gather'] = pkg
names = []
for package in ('engine', 'gpu_passes'):
    pk = importlib.import_module('photon_gather.' + package)
    for m in pkgutil.iter_modules(pk.__path__):
        importlib.import_module('photon_gather.' + package + '.' + m.name)
        names.append(package + '.' + m.name)
assert len(names) >= 12, names
print('bpy' in sys.modules, sorted(names))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("False"), out.stdout + out.stderr


@pytest.mark.parametrize("change, fragment", [
    ({"resolution": 8}, "'resolution' is 8"),
    ({"resolution": 9000}, "'resolution' is 9000"),
    ({"kernel_radius": 40}, "'kernel_radius' is 40"),
    ({"normal_threshold": 1.5}, "'normal_threshold'"),
    ({"photons": 0}, "'photons' is 0"),
    ({"atlas": "WORLD"}, "'atlas' is 'WORLD'"),
    ({"uv_map": " "}, "'uv_map' is empty"),
    ({"resolution": 16, "kernel_radius": 8}, "wider than the 16-texel"),
])
def test_settings_out_of_range_name_the_setting(change, fragment):
    with pytest.raises(BakeError, match=fragment.replace("(", r"\(")):
        BakeSettings(**change).validated()


def test_default_settings_are_valid():
    s = BakeSettings().validated()
    assert s.chart_padding >= s.kernel_radius + 1


def test_readme_architecture_tree_is_the_tree():
    """The README's architecture tree names every module and package of the add-on and
    of tools/, and names nothing that is not there."""
    import re
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    tree = readme.split("## Architecture", 1)[1].split("```", 2)[1]
    for folder in ("engine", "gpu_passes", "operators", "ui", "tools", "tools/devkit"):
        assert f"{folder.rsplit('/', 1)[-1]}/" in tree, folder
        for path in (ROOT / folder).glob("*.py"):
            if path.name != "__init__.py" or folder in ("engine", "gpu_passes", "operators"):
                assert path.name in tree or path.stem in tree, path
    for name in re.findall(r"[\w/]+\.(?:py|toml|md|txt)\b", tree):
        found = list(ROOT.glob(f"**/{name}"))
        assert found or (ROOT / name).exists(), f"README tree names {name}, not in the repo"
