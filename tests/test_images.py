"""Lightmap images (operators/images.py) through the bpy module: float storage, row
order, colour space, 32-bit EXR round trips, packing into an unsaved .blend, and the
failure paths leaving the image untouched.

Tolerances: every comparison here is exact (0). The pixels are float32 end to end:
foreach_set/foreach_get copy float32 bits, and a 32-bit float OpenEXR (lossless codec)
or a packed float image stores those same bits, so any difference is a bug (a half
float would turn 1e9 into inf and 1e-6 into 1.013e-6)."""
import os

import bpy
import numpy as np
import pytest

from photon_gather.engine.errors import BakeError
from photon_gather.operators import images


@pytest.fixture(autouse=True)
def empty_file():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _pixels(h, w, seed=0):
    rng = np.random.default_rng(seed)
    rgba = rng.random((h, w, 4), dtype=np.float32) * 10.0
    # Values a half float cannot hold, or holds only approximately.
    rgba[0, 0] = (1e9, 1e-6, 65505.0, 1.0)
    rgba[h - 1, w - 1] = (3.0e38, 1.0e-30, 0.1, 0.5)
    rgba[1, 2] = (0.0, 123456.789, 1.0 + 2.0 ** -23, 0.25)
    return rgba


def _state(image):
    return (image.source, image.filepath_raw, image.file_format, image.use_half_precision,
            image.is_dirty, image.packed_file is not None, tuple(image.size),
            image.colorspace_settings.name)


def _save_blend(tmp_path):
    path = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    return path


def test_float_image_layout_and_colorspace():
    h, w = 5, 7   # not square, so a transposed copy cannot pass
    rgba = _pixels(h, w)
    image = images.make_lightmap_image("LM", rgba)
    assert image.is_float and image.channels == 4
    assert tuple(image.size) == (w, h)
    assert image.colorspace_settings.name == "Non-Color"
    # Independent of read_pixels: Image.pixels index ((y*W)+x)*4+c is texel (x, y),
    # row 0 at the bottom, exactly as numpy rgba[y, x, c].
    flat = image.pixels[:]
    for (y, x) in ((0, 0), (0, 6), (4, 0), (2, 3), (4, 6)):
        for c in range(4):
            assert np.float32(flat[(y * w + x) * 4 + c]) == rgba[y, x, c]
    np.testing.assert_array_equal(images.read_pixels(image), rgba)


def test_float64_input_is_stored_as_float32():
    rgba = _pixels(3, 4).astype(np.float64) + 1e-12   # below float32's resolution
    image = images.make_lightmap_image("LM", rgba)
    np.testing.assert_array_equal(images.read_pixels(image), rgba.astype(np.float32))


def test_bad_shape_is_refused():
    with pytest.raises(ValueError):
        images.make_lightmap_image("LM", np.zeros((4, 4, 3), np.float32))


def test_existing_image_is_reused_and_resized():
    first = images.make_lightmap_image("LM", _pixels(4, 4, seed=1))
    count = len(bpy.data.images)
    rgba = _pixels(6, 9, seed=2)
    second = images.make_lightmap_image("ignored", rgba, existing=first)
    assert second == first and len(bpy.data.images) == count
    assert tuple(second.size) == (9, 6)
    np.testing.assert_array_equal(images.read_pixels(second), rgba)


def test_exr_round_trip_is_bit_exact(tmp_path):
    _save_blend(tmp_path)
    rgba = _pixels(6, 8)
    image = images.make_lightmap_image("Atlas 0", rgba)
    image.use_fake_user = True
    path = images.save_lightmap(image)
    expected = os.path.join(str(tmp_path), "photon_gather", bpy.path.clean_name("Atlas 0") + ".exr")
    assert os.path.normpath(path) == os.path.normpath(expected)
    assert os.path.isfile(path)
    assert image.filepath_raw.startswith("//photon_gather/")   # moves with the .blend
    assert image.file_format == "OPEN_EXR" and not image.use_half_precision
    assert image.packed_file is None

    with open(path, "rb") as f:
        assert f.read(4) == b"\x76\x2f\x31\x01"   # OpenEXR magic number
    loaded = bpy.data.images.load(path, check_existing=False)
    assert loaded.is_float
    np.testing.assert_array_equal(images.read_pixels(loaded), rgba)

    # Re-baking: same datablock, new size and values, same file overwritten.
    rgba2 = _pixels(3, 5, seed=7)
    again = images.make_lightmap_image("Atlas 0", rgba2, existing=image)
    assert again == image
    assert images.save_lightmap(again) == path
    reloaded = bpy.data.images.load(path, check_existing=False)
    assert tuple(reloaded.size) == (5, 3)
    np.testing.assert_array_equal(images.read_pixels(reloaded), rgba2)


def test_saved_blend_reopens_with_the_exr(tmp_path):
    blend = _save_blend(tmp_path)
    rgba = _pixels(4, 4, seed=3)
    image = images.make_lightmap_image("LM", rgba)
    image.use_fake_user = True
    images.save_lightmap(image)
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    image = bpy.data.images["LM"]
    assert image.colorspace_settings.name == "Non-Color"
    np.testing.assert_array_equal(images.read_pixels(image), rgba)


def test_unsaved_blend_packs_and_round_trips(tmp_path):
    assert bpy.data.filepath == ""
    rgba = _pixels(5, 6, seed=4)
    image = images.make_lightmap_image("LM", rgba)
    image.use_fake_user = True   # no object uses it in this test; keep it through the save
    assert images.save_lightmap(image) == ""
    assert image.packed_file is not None
    assert not any(tmp_path.iterdir())   # nothing written to disk

    blend = str(tmp_path / "packed.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    image = bpy.data.images["LM"]
    assert image.packed_file is not None
    assert image.is_float and image.colorspace_settings.name == "Non-Color"
    np.testing.assert_array_equal(images.read_pixels(image), rgba)
    assert [p.name for p in tmp_path.iterdir()] == ["packed.blend"]


def test_rebake_of_packed_image_repacks(tmp_path):
    image = images.make_lightmap_image("LM", _pixels(4, 4, seed=5))
    image.use_fake_user = True
    images.save_lightmap(image)
    rgba = _pixels(4, 4, seed=6)
    images.save_lightmap(images.make_lightmap_image("LM", rgba, existing=image))
    blend = str(tmp_path / "packed.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    np.testing.assert_array_equal(images.read_pixels(bpy.data.images["LM"]), rgba)


def test_packed_image_is_unpacked_once_saved_to_disk(tmp_path):
    rgba = _pixels(4, 4, seed=8)
    image = images.make_lightmap_image("LM", rgba)
    image.use_fake_user = True
    images.save_lightmap(image)          # unsaved .blend: packed
    _save_blend(tmp_path)
    path = images.save_lightmap(image)   # saved .blend: written beside it
    assert os.path.isfile(path) and image.packed_file is None
    np.testing.assert_array_equal(images.read_pixels(image), rgba)
    loaded = bpy.data.images.load(path, check_existing=False)
    np.testing.assert_array_equal(images.read_pixels(loaded), rgba)


def _assert_fails_untouched(image, directory, rgba, needle):
    before = _state(image)
    with pytest.raises(BakeError) as info:
        images.save_lightmap(image, directory)
    assert needle in str(info.value)
    assert _state(image) == before
    np.testing.assert_array_equal(images.read_pixels(image), rgba)
    return str(info.value)


def test_folder_that_cannot_be_created(tmp_path):
    _save_blend(tmp_path)
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    rgba = _pixels(4, 4)
    image = images.make_lightmap_image("LM", rgba)
    message = _assert_fails_untouched(image, str(blocker / "sub"), rgba, str(blocker / "sub"))
    assert os.strerror(20) in message or "Not a directory" in message or "exists" in message


def test_target_is_a_directory(tmp_path):
    _save_blend(tmp_path)
    (tmp_path / "out" / "LM.exr").mkdir(parents=True)
    rgba = _pixels(4, 4)
    image = images.make_lightmap_image("LM", rgba)
    message = _assert_fails_untouched(image, str(tmp_path / "out"), rgba,
                                      str(tmp_path / "out" / "LM.exr"))
    assert "directory" in message


def test_blender_save_failure_restores_image(tmp_path):
    # A dangling symlink passes the pre-checks; Blender's own write then fails (ENOENT
    # through the link), which exercises the restore after image.save() raised.
    _save_blend(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(str(tmp_path / "missing" / "LM.exr"), str(out / "LM.exr"))
    rgba = _pixels(4, 4)
    image = images.make_lightmap_image("LM", rgba)
    _assert_fails_untouched(image, str(out), rgba, str(out / "LM.exr"))
    # ... also for an image already saved once (source 'FILE'), the case of a re-bake.
    good = images.save_lightmap(image, str(tmp_path / "good"))
    rgba2 = _pixels(4, 4, seed=9)
    images.make_lightmap_image("LM", rgba2, existing=image)
    _assert_fails_untouched(image, str(out), rgba2, str(out / "LM.exr"))
    assert images.save_lightmap(image, str(tmp_path / "good")) == good


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root ignores directory permissions")
def test_read_only_folder(tmp_path):
    _save_blend(tmp_path)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        rgba = _pixels(4, 4)
        image = images.make_lightmap_image("LM", rgba)
        _assert_fails_untouched(image, str(locked), rgba, str(locked))
        _assert_fails_untouched(image, str(locked / "sub"), rgba, str(locked / "sub"))
    finally:
        locked.chmod(0o755)
