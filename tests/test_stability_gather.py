"""Stability, gather (whole bakes of the closed sphere, whose level is exact): N = 0, a
kernel wider than the charts, normal thresholds -1 and 1, neighbourhoods without any
photon (zero, never NaN), texels whose accepted area is zero.
(The estimator alone: tests/test_gather.py.)"""
import math

import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import configure, lightmap_level, run_job, select_only
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

RHO, POWER, BOUNCES = 0.5, 100.0, 16

CASES = {
    "N = 0": dict(kernel_radius=0),
    "N = 10, wider than most charts": dict(kernel_radius=10, resolution=64),
    "normal threshold -1": dict(normal_threshold=-1.0),
    "normal threshold 1": dict(normal_threshold=1.0),
    "BLEND method, N = 3": dict(kernel_radius=3, gather_method="BLEND"),
}
SEE = {"N = 0": "tests/test_gather.py::test_uniform_irradiance_is_exact",
       "N = 10, wider than most charts": "tests/test_gather.py::test_kernel_larger_than_image",
       "normal threshold -1": "tests/test_gather.py::test_normal_threshold_extremes",
       "normal threshold 1": "tests/test_gather.py::test_normal_threshold_extremes"}


def sphere_bake(**values):
    sphere, _, area = scenes.closed_sphere(albedo=RHO, subdivisions=2, power=POWER)
    settings = dict(photons=60_000, resolution=48, kernel_radius=2, max_bounces=BOUNCES, seed=10)
    settings.update(values)
    configure(**settings)
    select_only([sphere])
    rgb, maps, level = lightmap_level(run_job(), sphere)
    expected = POWER / area * RHO / (1 - RHO) * (1 - RHO ** BOUNCES) / math.pi
    return rgb, maps, level, expected


@pytest.mark.parametrize("case", list(CASES))
def test_gather_settings_keep_the_exact_level(case):
    rgb, maps, level, expected = sphere_bake(**CASES[case])
    err = abs(level / expected - 1)
    finite = bool(np.isfinite(rgb).all())
    # The area-weighted level is the photons' total over the area (noise < 1 % at 60k
    # photons x 2 deposits) whatever the kernel, plus the area map's edge error: 3 %.
    assert record(case, "finite; area-weighted level = closed-sphere value", "3 %",
                  f"{fmt(100 * err)} %", finite and err < 0.03, see=SEE.get(case)), err


def test_neighbourhoods_without_photons_are_zero_not_nan():
    rgb, maps, _, _ = sphere_bake(photons=200, kernel_radius=0, max_bounces=1)
    c = maps.surface_id > 0
    empty = float((rgb[c, 0] == 0).mean())
    ok = bool(np.isfinite(rgb).all()) and empty > 0.5 and (rgb >= 0).all()
    assert record("200 photons, N = 0", "texels without photons are 0, none NaN", "exact",
                  f"{fmt(100 * empty)} % of texels empty, all finite", ok,
                  see="tests/test_gather.py::test_no_photons_and_zero_area_give_zero"), empty


def test_texels_with_zero_accepted_area():
    """Existing UVs where a triangle collapsed in the world (zero area) still covers UV
    texels: those texels have a surface id but area 0, so the gather's denominator is 0."""
    sphere, _, _ = scenes.closed_sphere(albedo=RHO, subdivisions=2, power=POWER)
    configure(resolution=48, kernel_radius=1, photons=20_000)
    select_only([sphere])
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    mesh = sphere.data
    # Collapse a whole vertex ring in the world, keep its UVs: zero-area triangles.
    target = mesh.vertices[0].co.copy()
    for v in mesh.vertices[:6]:
        v.co = target
    configure(uv_source="EXISTING", keep_debug_maps=True)
    job = run_job()
    maps = job.groups[0].maps
    zero = int(((maps.surface_id > 0) & (maps.area == 0)).sum())
    rgb = images_mod.read_pixels(sphere.photon_gather.lightmap)[..., :3]
    ok = bool(np.isfinite(rgb).all())
    assert record("texels of zero world area", "lightmap finite where sum A = 0", "exact",
                  f"{zero} such texels, all finite", ok,
                  see="tests/test_gather.py::test_no_photons_and_zero_area_give_zero"), zero
