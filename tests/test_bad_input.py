"""Bad input, clear words (issue 9, part 6): an image texture whose file is missing or
unreadable is a warning naming the image and the material, and the bake goes on with the
socket's own colour; a .blend that cannot be opened, and bad batch arguments, are the one
line ``photon_gather: error: ...`` (never a traceback) and change nothing."""
import math
import os
import pathlib
import subprocess
import sys

import bpy
import numpy as np
import pytest

import photon_gather
from photon_gather.engine.errors import Warnings
from photon_gather.operators import batch as batch_mod
from photon_gather.operators import images as images_mod
from photon_gather.operators import shaders
from devkit import scenes
from support.bake_helpers import (bake_error, closed_room, configure, file_state,
                                  lightmap_level, make_light, run_job, select_only)

ROOT = pathlib.Path(photon_gather.__file__).resolve().parent

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


# --------------------------------------------------------------------------------------
# Image textures without pixels

def write_png(path, value=0.5):
    """A real 2 x 2 grey PNG at ``path``."""
    image = bpy.data.images.new("png_writer", 2, 2)
    image.pixels.foreach_set(np.full(16, value, dtype=np.float32))
    image.filepath_raw = str(path)
    image.file_format = "PNG"
    image.save()
    bpy.data.images.remove(image)


def link_image(material, image, socket="Base Color"):
    """An Image Texture node showing ``image`` plugged into the shader's colour socket."""
    tree = material.node_tree
    shader = next(n for n in tree.nodes if n.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"))
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.name = "Wall Texture"
    tex.image = image
    tree.links.new(tex.outputs["Color"], shader.inputs[socket])
    return tex


def moved_image(tmp_path, name="bricks.png"):
    """An image loaded from a real file that was then moved away (the usual case: a .blend
    opened on another machine): Blender has its path and no pixels."""
    path = tmp_path / name
    write_png(path)
    image = bpy.data.images.load(str(path))
    path.unlink()
    image.reload()
    return image, str(path)


def analyse(material):
    warnings = Warnings()
    return shaders.analyse_material(material, warnings), list(warnings)


def test_missing_image_is_warned_and_baked_as_if_unplugged(tmp_path):
    """The closed sphere (docs/physics.md) with base colour 0.5 and a texture whose file is
    gone: one warning naming the image, its file and the material; the bake finishes, and
    its lightmap is the one the same sphere bakes with the texture unplugged, bit for bit
    (the fallback is the socket's colour, and nothing else differs). Before, the missing
    texture was baked as albedo 1 (the level of 16 bounces at rho = 1 is 16x that of
    rho = 0.5)."""
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=0.5, subdivisions=2,
                                                power=100.0)
    material = sphere.data.materials[0]
    image, path = moved_image(tmp_path)
    tex = link_image(material, image)
    configure(photons=40_000, resolution=48, kernel_radius=2, max_bounces=16, seed=8,
              keep_debug_maps=True)
    select_only([sphere])
    job = run_job()

    missing = [w for w in job.report.warnings if "bricks.png" in w]
    assert len(missing) == 1, job.report.warnings
    message = missing[0]
    assert "Material 'SphereMaterial'" in message and f"'{image.name}'" in message
    assert path in message and "is missing" in message
    assert "(0.5, 0.5, 0.5)" in message and "magenta" in message, message
    info = job.materials[0]
    assert info.texture is None
    np.testing.assert_allclose(info.albedo, (0.5, 0.5, 0.5), atol=1e-6)

    fallback = images_mod.read_pixels(sphere.photon_gather.lightmap)[..., :3].copy()
    _, _, level = lightmap_level(job, sphere)
    # The closed sphere's exact level, E = Phi/A sum_{k<=B} rho^k / pi at rho = 0.5, within
    # the 4 % the textured sphere of the stability suite holds at these settings.
    expected = 100.0 / mesh_area * sum(0.5 ** k for k in range(1, 17)) / math.pi
    assert abs(level / expected - 1) < 0.04, (level, expected)

    material.node_tree.links.remove(tex.outputs["Color"].links[0])
    unplugged = run_job()
    assert not any("bricks.png" in w for w in unplugged.report.warnings)
    np.testing.assert_array_equal(
        images_mod.read_pixels(sphere.photon_gather.lightmap)[..., :3], fallback)


def test_missing_image_in_a_reopened_file_names_its_relative_path(tmp_path):
    """The realistic case: a saved .blend with a relative texture path, the texture folder
    not there when the file is opened again. The warning gives the path as stored and as
    resolved."""
    mat = scenes.make_material("Brick", (0.3, 0.2, 0.1), shader="DIFFUSE")
    (tmp_path / "textures").mkdir()
    write_png(tmp_path / "textures" / "wall.png")
    image = bpy.data.images.load(str(tmp_path / "textures" / "wall.png"))
    link_image(mat, image, socket="Color")
    mat.use_fake_user = True
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "room.blend"), relative_remap=True)
    (tmp_path / "textures" / "wall.png").unlink()
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "room.blend"))
    info, warnings = analyse(bpy.data.materials["Brick"])
    assert info.texture is None
    np.testing.assert_allclose(info.albedo, (0.3, 0.2, 0.1), atol=1e-6)
    [message] = warnings
    assert "Material 'Brick'" in message and "image 'wall.png'" in message
    assert "'//textures/wall.png'" in message
    assert str(tmp_path / "textures" / "wall.png") in message
    assert "Color socket's own colour (0.3, 0.2, 0.1)" in message, message


def test_unreadable_image_file_and_empty_node_are_warned():
    """A file that is there but is no image, and an Image Texture node without image."""
    import tempfile
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "garbage.png")
        with open(path, "wb") as f:
            f.write(b"not a png" * 20)
        image = bpy.data.images.load(path)
        _assert_socket_colour_used("Garbage", 0.25, image, "'garbage.png'", path,
                                   "could not be read")
    _assert_socket_colour_used("NoImage", 0.6, None, "'Wall Texture'", "has no image",
                               "(0.6, 0.6, 0.6)")


def _assert_socket_colour_used(name, grey, image, *phrases):
    """A material of base colour ``grey`` whose Image Texture node holds ``image`` (None:
    no image) is baked with the socket's colour, and one warning names the material and
    says each of ``phrases``."""
    mat = scenes.make_material(name, grey)
    link_image(mat, image)
    info, warnings = analyse(mat)
    assert info.texture is None and info.albedo == pytest.approx((grey,) * 3)
    [message] = warnings
    assert f"Material '{name}'" in message, message
    for phrase in phrases:
        assert phrase in message, (phrase, message)


def test_packed_and_generated_images_are_not_missing(tmp_path):
    """A packed image keeps its pixels when its file is gone; a generated one never had a
    file: both are baked as textures, without a warning."""
    path = tmp_path / "packed.png"
    write_png(path, 0.5)
    packed = bpy.data.images.load(str(path))
    packed.pack()
    path.unlink()
    generated = bpy.data.images.new("Generated", 4, 4)
    for image in (packed, generated):
        mat = scenes.make_material("M_" + image.name, 0.8)
        link_image(mat, image)
        info, warnings = analyse(mat)
        assert warnings == [], warnings
        assert info.texture is not None and info.texture.shape[:2] == tuple(image.size)[::-1]
        assert info.albedo == (1.0, 1.0, 1.0)


# --------------------------------------------------------------------------------------
# Batch: files Blender cannot open

def _batch(args, timeout=120):
    return subprocess.run([sys.executable, str(ROOT / "batch.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _one_error_line(proc, status=1):
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert proc.returncode == status, (proc.returncode, proc.stderr)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("photon_gather: error: "), proc.stderr
    return lines[0]


def _broken(kind, tmp_path):
    path = tmp_path / "x.blend"
    if kind == "random bytes":
        path.write_bytes(np.random.default_rng(1).bytes(4096))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        scenes.closed_sphere(subdivisions=1)
        whole = tmp_path / "whole.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(whole), compress=False)
        data = whole.read_bytes()
        assert data.startswith(b"BLENDER")  # a real .blend, cut in half
        path.write_bytes(data[: len(data) // 2])
    elif kind == "directory":
        path.mkdir()
    elif kind == "no read permission":
        if os.geteuid() == 0:
            pytest.skip("running as root: a file without read permission is still readable")
        write_png(tmp_path / "unused.png")
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
        path.chmod(0)
    elif kind == "missing":
        pass
    return path


@pytest.mark.parametrize("kind, reason", [
    ("random bytes", "as a .blend file: "),
    ("empty", "(the file is empty)"),
    ("truncated", "as a .blend file: "),
    ("directory", "it is a folder, not a .blend file"),
    ("no read permission", "Permission denied"),
    ("missing", "no such file"),
])
def test_batch_on_a_file_blender_cannot_open(kind, reason, tmp_path):
    path = _broken(kind, tmp_path)
    before = path.read_bytes() if path.is_file() else None
    line = _one_error_line(_batch([path, "bake", "--output", tmp_path / "out"]))
    if kind == "missing":
        assert line == f"photon_gather: error: no such file '{path}'"
    else:
        assert line.startswith(f"photon_gather: error: could not open '{path}'"), line
        assert reason in line, line
    if kind in ("random bytes", "empty", "truncated"):
        # Blender's own reason follows (its first line), naming the file it tried.
        assert line.split(": ", 3)[-1].strip() and str(path.resolve()) in line, line
    if before is not None:
        assert path.read_bytes() == before  # nothing written over it
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------
# Batch: bad arguments, through main() on the open file (the --command path) and the
# subprocess

def saved_scene(tmp_path):
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    configure(photons=20_000, resolution=32, kernel_radius=1)
    select_only(objects)
    blend = tmp_path / "room.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    return objects, blend


def test_main_on_the_open_file_bakes_and_reports_a_missing_image(tmp_path, capsys):
    """``--command photon_gather bake`` runs main(argv) on the file Blender opened: a good
    file bakes (status 0), and a missing texture is a warning line on stdout."""
    objects, blend = saved_scene(tmp_path)
    image, path = moved_image(tmp_path, "floor.png")
    link_image(objects[0].data.materials[0], image)
    assert batch_mod.main(["bake", "--no-save"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    warnings = [l for l in out.splitlines() if l.startswith("photon_gather: warning:")]
    assert any("'floor.png'" in l and "Material 'Room'" in l and path in l for l in warnings), out
    assert "photon_gather: Baked 2 objects" in out, out


@pytest.mark.parametrize("args, status, words", [
    (["bake", "--photons", "0"], 1, "Setting 'photons' is 0"),
    (["bake", "--seed", "-1"], 1, "Setting 'seed' is -1"),  # was "ValueError: expected ..."
    (["bake", "--objects", "Room", "PointLight"], 1, "Object 'PointLight' is a light, not a mesh"),
    (["bake", "--uv-source", "EXISTING", "--uv-map", "Nope"], 1, "no UV layer 'Nope'"),
    (["bake", "--photons", "many"], 2, "argument --photons: invalid int value: 'many'"),
    (["bake", "--lighting", "ALL"], 2, "argument --lighting: invalid choice: 'ALL'"),
    (["cook"], 2, "invalid choice: 'cook'"),
    ([], 2, "the following arguments are required"),
])
def test_main_bad_arguments_are_one_line_and_change_nothing(args, status, words, tmp_path,
                                                            capsys):
    """Every failure is one stderr line with status 1 (2 for a bad command line: argparse's
    usage dump and SystemExit from the 'bake' sub-parser are gone), and neither the open
    file nor the saved one changes."""
    _, blend = saved_scene(tmp_path)
    on_disk = blend.read_bytes()
    before = file_state()
    capsys.readouterr()
    assert batch_mod.main(args + ["--output", str(tmp_path / "out")] if args else args) == status
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("photon_gather: error: "), err
    assert words in lines[0], lines[0]
    assert file_state() == before
    assert blend.read_bytes() == on_disk
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_main_help_is_not_an_error(capsys):
    """``--help`` printed its text and then read as 'error: exit 0' with status 2."""
    assert batch_mod.main(["--help"]) == 0
    assert batch_mod.main(["bake", "--help"]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "--photons" in out


def test_batch_subprocess_bad_argument_is_one_line(tmp_path):
    """The same through ``python batch.py``: an invalid value for a 'bake' option was
    argparse's multi-line usage on stderr."""
    _, blend = saved_scene(tmp_path)
    on_disk = blend.read_bytes()
    line = _one_error_line(_batch([blend, "bake", "--photons", "many"]), status=2)
    assert "invalid int value: 'many'" in line
    line = _one_error_line(_batch([blend, "bake", "--seed", "-1"]), status=1)
    assert "Setting 'seed' is -1" in line
    assert blend.read_bytes() == on_disk


def test_one_line_takes_blenders_first_line():
    assert batch_mod.one_line(RuntimeError('Error: Cannot read file "x"\nmore\n')) == \
        'Cannot read file "x"'
    assert batch_mod.one_line(RuntimeError("")) == "RuntimeError"


def _linked_room(tmp_path):
    """The closed room saved as a library file and linked back into an empty scene
    (the objects, their meshes and materials all linked), with a light of our own."""
    closed_room()
    library = str(tmp_path / "library.blend")
    bpy.data.libraries.write(library, set(bpy.data.objects))
    scenes.reset()
    with bpy.data.libraries.load(library, link=True) as (src, dst):
        dst.objects = list(src.objects)
    for ob in dst.objects:
        bpy.context.scene.collection.objects.link(ob)
    make_light("POINT", location=(0.0, 0.0, 1.5), power=100.0)
    configure(photons=20_000, resolution=32)
    return dst.objects


def test_linked_objects_are_refused_by_name_and_change_nothing(tmp_path):
    """A lightmap on linked data would be lost on reload (the file does not save it):
    the bake refuses, naming the object, and changes nothing."""
    linked = _linked_room(tmp_path)
    assert all(ob.library is not None for ob in linked)
    select_only(linked)
    message = bake_error()
    assert "linked from a library" in message and "'Room'" in message and "'Block'" in message
    assert "Make Local" in message


def test_a_linked_material_is_refused_but_linked_shadow_casters_are_fine(tmp_path):
    """A local object with a linked material: refused, naming the material. A local
    object with a local material beside the linked room bakes, and the linked room
    (not selected) casts its shadows: the local floor tile inside the room receives
    the room's bounced light."""
    linked = _linked_room(tmp_path)
    room = next(ob for ob in linked if ob.name == "Room")
    tile = bpy.data.objects.new("Tile", bpy.data.meshes.new("Tile"))
    bpy.context.scene.collection.objects.link(tile)
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.2)
    bmesh.ops.translate(bm, vec=(-0.5, -0.5, 0.01), verts=bm.verts)
    bm.to_mesh(tile.data)
    bm.free()
    tile.data.materials.append(room.material_slots[0].material)  # linked
    select_only([tile])
    message = bake_error()
    assert "linked material" in message and "'Tile'" in message and "'Room'" in message
    tile.data.materials.clear()
    tile.data.materials.append(scenes.make_material("TileLocal", 0.5))
    job = run_job(objects=[tile])
    _, _, level = lightmap_level(job, tile)
    # Indirect light only: without the linked room traced there is nothing to bounce
    # off, and the tile would be black.
    assert level > 0
