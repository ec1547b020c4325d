"""The installable extension zip, end to end: ``tools/build_extension.py`` builds this
platform's zip (linux-x64 here) with its bundled wheels, and a fresh ``bpy`` process
installs it into a new user extension repository, enables it, bakes the demo Cornell box
from the installed copy (with moderngl, glcontext, xatlas and embreex importable only from the
wheels the zip carried), then disables and uninstalls it.

Every Blender user folder of that process (config, scripts, extensions, datafiles) points
into ``tmp_path``, so the user's real Blender configuration is never read or written. The
test is skipped only when the wheels are neither in wheels/ nor downloadable from PyPI."""
import importlib.util
import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import tomllib
import urllib.request
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("build_extension",
                                               ROOT / "tools" / "build_extension.py")
build_extension = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build_extension)

DEMO = ROOT / "demo" / "cornell_box.blend"
BUNDLED = ("moderngl", "_moderngl", "glcontext", "xatlas", "embreex")


def _this_platform(blender_ext):
    return blender_ext.platform_from_this_system()


def _index_reachable():
    url = os.environ.get("PIP_INDEX_URL", "https://pypi.org/simple/").rstrip("/") + "/moderngl/"
    try:
        with urllib.request.urlopen(url, timeout=15) as response:
            return response.status == 200
    except OSError:
        return False


@pytest.fixture(scope="module")
def blender_ext():
    return build_extension.find_blender_ext()[2]


def test_committed_manifest_passes_blenders_validation(blender_ext, tmp_path):
    """The manifest as committed (wheels need not be present) validates with Blender's own
    tool and its list of valid tags, and lists CPython 3.11 wheels for every platform it
    declares, never numpy."""
    prefix, extra, _, _ = build_extension.find_blender_ext()
    lines = build_extension.run_tool(prefix, ["validate", str(ROOT)], extra)
    assert any("Success" in line for line in lines), lines
    manifest = build_extension.read_manifest(ROOT / "blender_manifest.toml")
    per_platform = build_extension.wheels_by_platform(manifest, blender_ext)
    assert set(per_platform) == {"linux-x64", "windows-x64", "macos-arm64", "macos-x64"}
    for platform, wheels in per_platform.items():
        names = sorted(pathlib.PurePosixPath(w).name.split("-")[0] for w in wheels)
        assert names == ["embreex", "glcontext", "moderngl", "pyoidn", "xatlas"], \
            (platform, wheels)
    assert set(manifest["permissions"]) == {"files"}


def test_a_manifest_problem_fails_the_build(tmp_path):
    """Blender's tool rejecting the manifest (here a tagline over 64 characters) is an
    error of the build, not a message it prints and goes past."""
    prefix, extra, _, _ = build_extension.find_blender_ext()
    text = (ROOT / "blender_manifest.toml").read_text()
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "blender_manifest.toml").write_text(
        text.replace('tagline = "', 'tagline = "Far too long a tagline, ' + "x" * 64, 1))
    with pytest.raises(build_extension.BuildError, match="64 characters"):
        build_extension.run_tool(prefix, ["validate", str(tmp_path)], extra)


@pytest.fixture(scope="module")
def platform_zip(tmp_path_factory, blender_ext):
    """This platform's zip, built into a temporary dist folder. Wheels already in wheels/
    are reused; the others are downloaded into a temporary folder."""
    platform = _this_platform(blender_ext)
    manifest = build_extension.read_manifest(ROOT / "blender_manifest.toml")
    per_platform = build_extension.wheels_by_platform(manifest, blender_ext)
    if platform not in per_platform:
        pytest.skip(f"the extension bundles no wheels for this platform ({platform})")
    tmp = tmp_path_factory.mktemp("extension_build")
    wheels_dir = tmp / "wheels"
    wheels_dir.mkdir()
    missing = []
    for wheel in per_platform[platform]:
        name = pathlib.PurePosixPath(wheel).name
        if (ROOT / "wheels" / name).is_file():
            shutil.copy2(ROOT / "wheels" / name, wheels_dir)
        else:
            missing.append(name)
    if missing and not _index_reachable():
        pytest.skip("PyPI cannot be reached to download the bundled wheels: "
                    + ", ".join(missing))
    built = build_extension.build([platform], build_all=False, wheels_dir=wheels_dir,
                                  dist_dir=tmp / "dist")
    assert len(built) == 1
    return platform, built[0][0], per_platform[platform]


def test_zip_holds_the_package_and_only_this_platforms_wheels(platform_zip):
    platform, path, wheels = platform_zip
    assert path.name == f"photon_gather-0.1.0-{platform.replace('-', '_')}.zip"
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    assert {"__init__.py", "gpu_passes/gather.py", "gpu_passes/gather_loop.frag.glsl",
            "engine/photon_tracing.py",
            "operators/bake.py", "ui/panel.py"} <= names
    assert sorted(n for n in names if n.endswith(".whl")) == sorted(w[2:] for w in wheels)
    assert {n.split("/")[0] for n in names} <= {
        "__init__.py", "blender_manifest.toml", "engine", "gpu_passes", "operators", "ui", "wheels",
        "README.md", "LICENSE"}, names
    assert not any(n.rpartition("/")[2].startswith("numpy") for n in names)
    assert manifest["build"]["generated"]["platforms"] == [platform]
    assert manifest["build"]["generated"]["wheels"] == wheels


_INSTALL_SCRIPT = textwrap.dedent(r'''
    import importlib.machinery, json, os, pathlib, sys
    zip_path, blend_path, work = sys.argv[1:4]
    BUNDLED = {bundled!r}

    import bpy
    import addon_utils

    # Nothing may touch the real Blender configuration.
    for kind in ("CONFIG", "SCRIPTS", "EXTENSIONS", "DATAFILES"):
        folder = bpy.utils.user_resource(kind)
        assert folder.startswith(work), (kind, folder)

    site = bpy.utils.user_resource(
        "EXTENSIONS", path=os.path.join(".local", "lib",
                                        "python{{}}.{{}}".format(*sys.version_info[:2]),
                                        "site-packages"))

    class OnlyFromTheExtensionWheels:
        """The venv running this has moderngl, glcontext and xatlas too; the installed
        add-on must work with the ones its zip carried, so hide every other copy."""
        def find_spec(self, name, path=None, target=None):
            if name in BUNDLED:
                spec = importlib.machinery.PathFinder.find_spec(name, [site])
                if spec is None:
                    raise ImportError(f"{{name}} is not in the extension's wheels ({{site}})")
                return spec
            return None

    sys.meta_path.insert(0, OnlyFromTheExtensionWheels())
    result = {{}}
    prefs = bpy.context.preferences
    repo_dir = os.path.join(work, "repo")
    repo = prefs.extensions.repos.new(name="Photon Gather Test", module="pg_test",
                                      custom_directory=repo_dir, source="USER")
    result["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="pg_test", enable_on_install=True))
    module = "bl_ext.pg_test.photon_gather"
    result["enabled"] = addon_utils.check(module)[1]
    result["installed_files"] = sorted(os.listdir(os.path.join(repo_dir, "photon_gather")))
    result["operator"] = hasattr(bpy.types, "PHOTON_GATHER_OT_bake")

    bpy.ops.wm.open_mainfile(filepath=blend_path)
    scene = bpy.context.scene
    scene.photon_gather.photons = 20000
    scene.photon_gather.resolution = 64
    meshes = [ob for ob in scene.objects if ob.type == "MESH"]
    for ob in scene.objects:
        ob.select_set(ob.type == "MESH")
    bpy.context.view_layer.objects.active = meshes[0]
    result["bake"] = sorted(bpy.ops.photon_gather.bake())
    lit = {{}}
    for ob in meshes:
        image = ob.photon_gather.lightmap
        if image is None:
            lit[ob.name] = None
            continue
        import numpy as np
        px = np.empty(len(image.pixels), dtype=np.float32)
        image.pixels.foreach_get(px)
        lit[ob.name] = [bool(np.isfinite(px).all()), float(px.reshape(-1, 4)[:, :3].max())]
    result["lightmaps"] = lit
    result["exr"] = sorted(p.name for p in pathlib.Path(blend_path).parent.glob("photon_gather/*.exr"))
    result["imported_by_bake"] = sorted(name for name in BUNDLED if name in sys.modules)
    import moderngl, glcontext, xatlas, embreex  # all load from the wheels (the finder above)
    result["modules"] = {{name: getattr(sys.modules.get(name), "__file__", None)
                         for name in BUNDLED}}
    gl = sys.modules[module + ".gpu_passes.gl_context"]
    result["gl"] = gl.get_context() is not None
    result["gl_failure"] = gl.failure_reason()

    bpy.ops.preferences.addon_disable(module=module)
    result["disabled"] = not addon_utils.check(module)[1]
    result["unregistered"] = not (hasattr(bpy.types, "PHOTON_GATHER_OT_bake")
                                  or hasattr(bpy.types.Scene, "photon_gather"))
    index = list(prefs.extensions.repos).index(repo)
    result["uninstall"] = sorted(bpy.ops.extensions.package_uninstall(
        repo_index=index, pkg_id="photon_gather"))
    result["package_left"] = os.path.exists(os.path.join(repo_dir, "photon_gather"))
    result["wheels_left"] = sorted(n for n in (os.listdir(site) if os.path.isdir(site) else ())
                                   if n.split("-")[0].split(".")[0] in BUNDLED)
    prefs.extensions.repos.remove(repo)
    print("RESULT " + json.dumps(result))
''')


@pytest.mark.parametrize("no_gl", [False, True], ids=["GL", "NO_GL"])
def test_install_enable_bake_disable_remove(platform_zip, tmp_path, no_gl):
    """NO_GL: as on a machine where no OpenGL context can be made at all; the installed
    add-on must still enable and bake, with the numpy passes, and say so once."""
    _, zip_path, _ = platform_zip
    work = tmp_path / "blender"
    env = dict(os.environ)
    for var, sub in (("BLENDER_USER_CONFIG", "config"), ("BLENDER_USER_SCRIPTS", "scripts"),
                     ("BLENDER_USER_EXTENSIONS", "extensions"),
                     ("BLENDER_USER_DATAFILES", "datafiles"),
                     ("BLENDER_USER_RESOURCES", "resources")):
        env[var] = str(work / sub)
    env.pop("PHOTON_GATHER_NO_GL", None)
    if no_gl:
        env["PHOTON_GATHER_NO_GL"] = "1"
    scene_dir = tmp_path / "scene"
    scene_dir.mkdir()
    blend = scene_dir / DEMO.name  # lightmaps are written beside the file: keep it in tmp
    shutil.copy2(DEMO, blend)
    script = tmp_path / "install_and_bake.py"
    script.write_text(_INSTALL_SCRIPT.format(bundled=BUNDLED))
    run = subprocess.run([sys.executable, str(script), str(zip_path), str(blend), str(work)],
                         capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-3000:] + run.stderr[-3000:]
    r = json.loads(lines[-1][len("RESULT "):])

    assert r["install"] == ["FINISHED"]
    assert r["enabled"] and r["operator"]
    assert "blender_manifest.toml" in r["installed_files"]
    assert "tests" not in r["installed_files"]
    assert r["bake"] == ["FINISHED"], run.stdout[-3000:] + run.stderr[-3000:]
    assert r["lightmaps"] and all(v is not None and v[0] and v[1] > 0
                                  for v in r["lightmaps"].values()), r["lightmaps"]
    assert r["exr"], "no OpenEXR lightmap was written beside the .blend file"
    site = str(work / "extensions")
    for name in ("moderngl", "glcontext", "xatlas", "embreex"):  # the zip's wheels only
        assert r["modules"][name] and r["modules"][name].startswith(site), r["modules"]
    # The default tracer (AUTO) loaded Embree from the zip's wheel in the bake's process.
    assert "embreex" in r["imported_by_bake"], r["imported_by_bake"]
    # xatlas runs in a forked child (engine/atlas.py), so only the GL modules show up
    # as imported in this process; the bake's UVs prove xatlas ran from the zip's wheel
    # (the module paths above), and moderngl is imported exactly when GL is used.
    assert ("moderngl" in r["imported_by_bake"]) is (not no_gl), r["imported_by_bake"]
    gather_warnings = [line for line in run.stdout.splitlines()
                       if line.startswith("Warning:") and "numpy gather" in line]
    if no_gl:
        assert not r["gl"] and "PHOTON_GATHER_NO_GL" in r["gl_failure"]
        assert len(gather_warnings) == 1, run.stdout[-3000:]
    elif not r["gl"]:  # no context on this machine: allowed, but it must say why, once
        assert r["gl_failure"] and len(gather_warnings) == 1, run.stdout[-3000:]
    else:
        assert gather_warnings == []
    assert r["disabled"] and r["unregistered"]
    assert r["uninstall"] == ["FINISHED"]
    assert not r["package_left"]
    assert r["wheels_left"] == []
