"""Stability, scale: one scene modelled at 1e-4 m, 1 m and 1e5 m (light power scaled by
s^2 so the irradiance is unchanged) bakes to the same lightmap within noise, so every ray
offset and epsilon of the bake is relative to the scene, none absolute.
(The tracer alone: tests/test_photon_tracing.py::test_scale_invariance.)"""
import math

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from photon_gather.operators import images as images_mod
from support.bake_helpers import closed_room, configure, make_light, run_job, select_only
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

SCALES = (1e-4, 1.0, 1e5)


def bake_at(scale, lighting):
    objects = closed_room()
    for ob in objects:
        ob.data.transform(Matrix.Scale(scale, 4))
    make_light("POINT", location=(-0.3 * scale, -0.2 * scale, 1.4 * scale), power=100.0 * scale ** 2)
    configure(photons=30_000, resolution=32, kernel_radius=1, lighting=lighting,
              direct_samples=4, keep_debug_maps=True, seed=4)
    select_only(objects)
    job = run_job()
    ob = objects[0]
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    ids = job.groups[0].maps.surface_id
    area = job.groups[0].maps.area / scale ** 2
    uvs = np.concatenate(job.groups[0].uvs)
    return rgb, ids, area, uvs


@pytest.mark.parametrize("lighting", ["INDIRECT", "FULL"])
def test_same_lightmap_at_every_scale(lighting):
    results = {}
    for s in SCALES:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        results[s] = bake_at(s, lighting)
    ref_rgb, ref_ids, ref_area, ref_uv = results[1.0]
    covered = ref_ids > 0
    ref_level = (ref_rgb[covered, 0] * ref_area[covered]).sum() / ref_area[covered].sum()
    for s in (1e-4, 1e5):
        rgb, ids, area, uv = results[s]
        assert np.isfinite(rgb).all() and (rgb >= 0).all()
        same_layout = np.array_equal(ids, ref_ids) and np.allclose(uv, ref_uv, atol=1e-4)
        level = (rgb[ids > 0, 0] * area[ids > 0]).sum() / area[ids > 0].sum()
        level_err = abs(level / ref_level - 1)
        # Same seed and same layout: the photons follow the same paths up to float
        # rounding, so texels agree far below the Monte Carlo noise (~5 % per texel at
        # 30k photons); 2 % on the mean level and 5 % RMS per texel leave room for the
        # few paths that float rounding sends another way.
        rms = math.sqrt(np.mean((rgb[covered, 0] - ref_rgb[covered, 0]) ** 2)) / ref_level \
            if same_layout else float("nan")
        ok = same_layout and level_err < 0.02 and rms < 0.05
        assert record(f"{lighting.lower()}, {s:g} m vs 1 m",
                      "same UV layout, area-weighted level and per-texel lightmap",
                      "level 2 %, per-texel RMS 5 % (30k photons)",
                      f"layout {'same' if same_layout else 'DIFFERENT'}, level {fmt(100 * level_err)} %, "
                      f"RMS {fmt(100 * rms)} %", ok,
                      see="tests/test_photon_tracing.py::test_scale_invariance (tracer)"), \
            (s, same_layout, level_err, rms)
