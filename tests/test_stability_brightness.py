"""Stability, brightness: light power from 1e-6 W to 1e9 W scales the lightmap linearly
(same seed, same paths: the ratio is exact to float32 rounding), nothing overflows, and
the saved OpenEXR files hold the values bit for bit (32-bit float: half floats would turn
1e9 W into inf and 1e-6 W into 0)."""
import bpy
import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from support.bake_helpers import closed_room, configure, make_light, run_job, select_only
from support.stability_record import fmt, record

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

POWERS = (1e-6, 1.0, 1e9)


def bake(power, tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    objects = closed_room()
    make_light("POINT", location=(-0.3, -0.2, 1.4), power=power)
    configure(photons=20_000, resolution=32, kernel_radius=1, lighting="FULL",
              direct_samples=4, seed=6)
    select_only(objects)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / f"p{power:g}.blend"))
    job = run_job()
    image = objects[0].photon_gather.lightmap
    pixels = images_mod.read_pixels(image).astype(np.float64)
    (path,) = job.report.paths
    saved = bpy.data.images.load(path, check_existing=False)
    on_disk = images_mod.read_pixels(saved).astype(np.float64)
    bpy.data.images.remove(saved)
    return pixels, on_disk


def test_lightmap_is_linear_in_power_and_exr_holds_it(tmp_path):
    maps = {p: bake(p, tmp_path) for p in POWERS}
    ref = maps[1.0][0][..., :3]
    lit = ref > 0
    for p in POWERS:
        pixels, on_disk = maps[p]
        finite = bool(np.isfinite(pixels).all())
        ratio = pixels[..., :3][lit] / (ref[lit] * p)
        lin_err = float(np.abs(ratio - 1).max())
        exact_file = bool(np.array_equal(pixels, on_disk))
        peak = float(pixels[..., :3].max())
        # 1e-5: float32 rounding of the flux sums, the gather and the division (a few
        # ulps of 6e-8 each); a nonlinearity (clamp, overflow, denormal flush) is >> that.
        ok = finite and lin_err < 1e-5 and exact_file
        assert record(f"point light {p:g} W", "lightmap / power equals the 1 W bake; EXR "
                      "read back equals the image", "1e-5 relative (float32 rounding); EXR exact",
                      f"max deviation {fmt(lin_err)}, peak texel {fmt(peak)}, EXR "
                      f"{'bit-exact' if exact_file else 'DIFFERS'}", ok), (p, lin_err, exact_file)


def test_accumulation_of_a_million_photons_in_few_texels_loses_nothing():
    """Accumulation (the issue's own family): a 16 x 16 lightmap on a black plane under a
    point light, 1M photons, every one carrying P/N; the float64 photon texture must hold
    exactly deposits x P/N (a float32 sum would stall ~2^24 photons into one texel), and the
    gather with N = 0 must hand every texel's flux on unchanged."""
    import bmesh
    from devkit import scenes

    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
    plane = scenes._object_from_bmesh("Plane", bm, scenes.make_material("Black", 0.0))
    make_light("POINT", location=(0.0, 0.0, 0.05), power=10.0)
    photons = 1_000_000
    configure(photons=photons, resolution=16, kernel_radius=0, seed=7)
    select_only([plane])
    from photon_gather.engine import photon_tracing
    # The bake gives the scene as the tracer sees it; albedo 0 deposits nothing indirect,
    # so the million photons' first hits are traced into the bake's own lightmap texels.
    job = run_job(photons=10_000, lighting="INDIRECT", max_bounces=1)
    result = photon_tracing.trace(job.tscene, job.lights, job.emitters, photons, 1, 7, True)
    flux = result.flux[0]
    exact = result.deposits * (10.0 / photons)
    err = abs(flux[..., 0].sum() / exact - 1)
    texels = int((flux[..., 0] > 0).sum())
    maps = job.groups[0].maps
    from photon_gather.gpu_passes import gather
    g = gather.gather(flux, maps.area, maps.surface_id, maps.normal, 0, 0.9).irradiance
    ok_mask = maps.surface_id > 0
    handed = float((g[..., 0].astype(np.float64) * maps.area)[ok_mask].sum())
    lost = abs(handed / flux[..., 0][ok_mask].sum() - 1)
    ok = err < 1e-12 and lost < 1e-5 and result.deposits > 300_000
    assert record(f"{photons:,} photons into {texels} texels", "photon texture sum equals "
                  "deposits x P/N; gather (N = 0) keeps every texel's flux",
                  "1e-12 (float64); gather 1e-5 (float32 texture)",
                  f"{result.deposits:,} deposits, sum error {fmt(err)}, gather loss {fmt(lost)}",
                  ok, family="accumulation",
                  see="tests/test_photon_textures.py::test_ten_million_photons_sum_exactly (10M)"), \
        (err, lost)
