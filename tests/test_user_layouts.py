"""The UV layouts users bring (issue 9): Blender's Lightmap Pack (one island per face,
islands that touch) and Smart UV Project, baked with the default settings (only photons,
resolution and the user's layer named), against the exact closed sphere of docs/physics.md
and against the add-on's own atlas at the same photons; and the layout warnings."""
import math

import numpy as np
import pytest

from photon_gather.operators import images as images_mod
from devkit import scenes
from support.bake_helpers import run_job, select_only

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

POWER, RHO = 100.0, 0.5
from photon_gather.engine.lights import LUMINANCE as LUMA  # noqa: E402


def _sphere_bake(layout, photons=300_000, resolution=128, **values):
    sphere, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=RHO, subdivisions=3,
                                                power=POWER)
    if layout != "GENERATE":
        scenes.blender_unwrap(sphere, "PhotonLightmap", layout)
        values.setdefault("uv_source", "EXISTING")
    select_only([sphere])
    job = run_job(photons=photons, resolution=resolution, **values)
    rgb = images_mod.read_pixels(sphere.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = job.groups[0].maps
    whole = (maps.surface_id > 0) & (maps.coverage >= 0.999)
    exact = POWER / mesh_area * RHO / (1 - RHO) / math.pi
    lum = rgb[whole] @ LUMA
    level = float(np.sum(lum * maps.area[whole]) / np.sum(maps.area[whole]))
    rmse = float(np.sqrt(np.mean((lum - exact) ** 2)) / exact)
    return job, level / exact, rmse


@pytest.mark.parametrize("layout", ["LIGHTMAP", "SMART"])
def test_blender_layouts_hold_the_exact_level(layout):
    """Lightmap Pack made the level +2.7 % (a texel shared by two islands had both
    islands' area and one island's photons: systematic, not noise). Each texel now holds
    its owner island alone, so the level is exact: the mean over ~10k texels of 300k
    photons' gather has noise ~0.3 %; 1 % is three times that plus the tessellation."""
    job, level, rmse = _sphere_bake(layout)
    assert level == pytest.approx(1.0, abs=0.01), (level, rmse)
    # Noise at the default target (3 %) everywhere: the automatic radius meets it and
    # there is no bias on the uniform sphere; the error stays near the target.
    assert rmse < 0.045, rmse


def test_lightmap_pack_within_1_3x_of_the_generated_atlas_at_equal_photons():
    """The issue's goal, at the default settings, the same photons and resolution: the
    per-face islands of Lightmap Pack (one island per face, 1280 of them) gather across
    their seams, so their error is within 1.3x of the add-on's atlas (big charts), though
    Lightmap Pack fills 2.4x more texels of the image (fewer photons per texel). The
    paper's gather, stopped at every island (LOOP, its automatic radius), is not.

    The kernel's layout robustness is under test, so both bake without the denoiser:
    with the default one the generated atlas is denoised (1.66 % here) while Lightmap
    Pack's islands are too small for it and keep the kernel (3.1 %: 1.9x; README)."""
    _, level_gen, rmse_gen = _sphere_bake("GENERATE", denoiser="NONE")
    scenes.reset()
    job, level_lp, rmse_lp = _sphere_bake("LIGHTMAP", denoiser="NONE")
    assert job.report.seam_texels > 0.5  # most texels gathered across a seam
    scenes.reset()
    _, _, rmse_cut = _sphere_bake("LIGHTMAP", gather_method="LOOP")
    assert rmse_lp <= 1.3 * rmse_gen, (rmse_lp, rmse_gen)
    assert rmse_cut > 1.3 * rmse_gen, (rmse_cut, rmse_gen)
    assert level_lp == pytest.approx(1.0, abs=0.01)


def test_touching_and_overlapping_islands_are_named():
    """Islands with no margin share texels and are mixed by bilinear filtering at render:
    a warning names the object and what to do. Overlaps are named too."""
    sphere, _, _ = scenes.closed_sphere(radius=1.0, albedo=RHO, subdivisions=2, power=POWER)
    scenes.blender_unwrap(sphere, "PhotonLightmap", "LIGHTMAP", margin=0.0)
    select_only([sphere])
    job = run_job(photons=20_000, resolution=64, uv_source="EXISTING")
    touching = [w for w in job.report.warnings if "touch" in w]
    assert len(touching) == 1 and "'Sphere'" in touching[0] and "margin" in touching[0]
    # An overlap: every face on the same UV square.
    mesh = sphere.data
    uv = mesh.uv_layers["PhotonLightmap"].uv
    coords = np.tile(np.array([[0.1, 0.1], [0.6, 0.1], [0.1, 0.6]]), (len(mesh.loops) // 3 + 1, 1))
    uv.foreach_set("vector", coords[:len(mesh.loops)].reshape(-1))
    job = run_job(photons=20_000, resolution=64, uv_source="EXISTING")
    overlap = [w for w in job.report.warnings if "more than one" in w]
    assert len(overlap) == 1 and "'Sphere'" in overlap[0] and "Lightmap Pack" in overlap[0]
