"""Invalid texels in a whole bake (issue 9, part 5): the Cornell box's floor under its two
boxes is found (engine/validity.py), left out of the gather and dilated over, so the
lit floor next to a box is neither darkened nor leaking. Judged against Cycles' 64-bounce
bake of the same UV layout, per surface, the floor outside a 1.5-texel band around the
boxes against the other surfaces (the issue's goal: within 1.5x)."""
import numpy as np
import pytest

import bpy

from photon_gather.engine import validity
from photon_gather.operators import images as images_mod
from devkit import scenes
from devkit.cycles_bake import cycles_bake
from support.bake_helpers import configure, run_job, select_only

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

RES = 96
from photon_gather.engine.lights import LUMINANCE as LUMA  # noqa: E402


def _grow(mask, texels):
    out = mask.copy()
    for _ in range(texels):
        pad = np.pad(out, 1)
        h, w = out.shape
        out = np.zeros_like(out)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                out |= pad[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
    return out


def _surface_errors(job, ours, ref_a, ref_b, objects):
    """Noise-subtracted relative RMSE per object over its whole, valid texels (and for the
    floor outside the band around invalid texels). Reference = (A + B) / 2, its own noise
    variance mean((A - B)^2) / 4 subtracted (benchmarks/metrics.py's rule)."""
    group = job.groups[0]
    maps = group.maps
    ref = 0.5 * (ref_a + ref_b)
    invalid = (maps.surface_id > 0) & ~group.valid
    band = _grow(invalid, 2)  # 1.5 texels and the partly covered ring
    errors = {}
    for r, ids in zip(group.records, group.chart_ids):
        mask = np.isin(maps.surface_id, np.unique(ids)) & (maps.coverage >= 0.999) & group.valid
        if r.name == "Floor":
            mask &= ~band
        o, a, b, m = ours[mask] @ LUMA, ref_a[mask] @ LUMA, ref_b[mask] @ LUMA, ref[mask] @ LUMA
        err2 = np.mean((o - m) ** 2) - np.mean((a - b) ** 2) / 4
        errors[r.name] = float(np.sqrt(max(err2, 0.0)) / m.mean())
    return errors, invalid


def _bake(objects, photons, **values):
    return run_job(photons=photons, resolution=RES, uv_source="EXISTING", **values)


def test_cornell_floor_next_to_the_boxes_matches_cycles(monkeypatch):
    made = scenes.cornell_box()
    objects = [ob for ob in made.values() if ob.type == "MESH"]
    configure(resolution=RES, uv_source="GENERATE")
    select_only(objects)
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}
    ref_a, _ = cycles_bake(objects, "PhotonLightmap", RES, RES, samples=128, seed=1)
    ref_b, _ = cycles_bake(objects, "PhotonLightmap", RES, RES, samples=128, seed=2)
    job = _bake(objects, 1_500_000)
    ours = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].astype(float)
    errors, invalid = _surface_errors(job, ours, ref_a, ref_b, objects)
    # The boxes' footprints: 0.3 x 0.3 m each of the 1 m floor, in texels of the floor's
    # chart (its area per texel from the texel maps); the test finds them within 15 %
    # (the footprint's edge texels are half in, half out).
    maps = job.groups[0].maps
    floor_ids = np.unique(job.groups[0].chart_ids[[r.name for r in job.groups[0].records]
                                                    .index("Floor")])
    floor = np.isin(maps.surface_id, floor_ids)
    texel_area = np.median(maps.area[floor & (maps.coverage >= 0.999)])
    expect = 2 * 0.09 / texel_area
    found = int((invalid & floor).sum())
    assert abs(found / expect - 1) < 0.15, (found, expect)
    others = [e for name, e in errors.items() if name != "Floor"]
    # The issue's goal: the visible floor within 1.5x of the other surfaces' (median).
    assert errors["Floor"] <= 1.5 * float(np.median(others)), errors
    # At a wide fixed kernel (radius 6, as an expert might set), without the invalid-texel
    # test the zero-photon texels under the boxes darken the floor beyond the band (the
    # issue measured 1.7x the other surfaces' error at radius 4, 3.7x at 8); with it not.
    wide = {}
    for test_on in (True, False):
        if not test_on:
            monkeypatch.setattr(validity, "invalid_texels",
                                lambda scene, maps, **kw: np.zeros(maps.surface_id.shape, bool))
        # The kernel itself is under test: no denoiser (it would take the ungathered map).
        job_w = _bake(objects, 1_500_000, kernel_radius=6, denoiser="NONE")
        ours_w = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].astype(float)
        job_w.groups[0].valid = job.groups[0].valid  # measure on the same texels
        wide[test_on] = _surface_errors(job_w, ours_w, ref_a, ref_b, objects)[0]["Floor"]
    print("floor error, defaults:", errors["Floor"], "others (median):", np.median(others),
          "radius 6 with / without the test:", wide[True], wide[False])
    assert wide[False] > 1.2 * wide[True], wide
