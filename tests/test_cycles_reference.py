"""Validate the Cycles reference baker (tools/devkit/cycles_bake.py) against physics, so
the photon-gather tests can trust it: the closed diffuse sphere of docs/physics.md, whose
indirect irradiance is uniform and known exactly (E_ind = Phi / A_mesh * rho / (1 - rho)).
Also: the coverage mask matches an independent rasterisation of the UV layout, and the
bake leaves the scene exactly as it was.
"""
import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from devkit import scenes  # noqa: E402  (tests/ is on sys.path under pytest rootdir)
from devkit.cycles_bake import cycles_bake, cycles_bake_timed  # noqa: E402

UV = "RefLightmap"
RES = 64
SAMPLES = 512
POWER = 100.0
ALBEDO = 0.5


def _sphere(light):
    scenes.reset()
    sphere, lamp, area = scenes.closed_sphere(radius=1.0, albedo=ALBEDO, subdivisions=3,
                                              light=light, power=POWER)
    scenes.uv_unwrap_simple([sphere], UV, RES)
    return sphere, lamp, area


def _indirect_expected(flux, area):
    """E_ind / pi inside a closed Lambertian sphere (docs/physics.md)."""
    return flux / area * ALBEDO / (1.0 - ALBEDO) / math.pi


def _two_seed_stats(sphere):
    """Bake twice with different seeds. Returns (mean level, relative standard error of
    that mean, per-texel relative noise of one bake, systematic relative non-uniformity).

    The difference of two seeds is pure Monte Carlo noise (Var(a - b) = 2 sigma_n^2), so
    whatever spread the average image has beyond its noise (sigma_n^2 / 2) is systematic.
    """
    a, cov_a, seconds = cycles_bake_timed([sphere], UV, RES, RES, samples=SAMPLES, seed=0)
    b, cov_b = cycles_bake([sphere], UV, RES, RES, samples=SAMPLES, seed=1)
    assert np.array_equal(cov_a, cov_b)  # coverage depends on the UV layout only
    va, vb = a[cov_a].mean(axis=1), b[cov_b].mean(axis=1)
    avg = 0.5 * (va + vb)
    mean = float(avg.mean())
    noise = float(np.std(va - vb) / math.sqrt(2.0)) / mean
    sem = noise / math.sqrt(2.0 * avg.size)
    systematic = math.sqrt(max(0.0, float(avg.var()) / mean**2 - noise**2 / 2.0))
    print(f"covered {avg.size} texels, {seconds:.2f} s/bake, level {mean:.5f}, "
          f"sem {sem:.4%}, texel noise {noise:.3%}, systematic {systematic:.3%}")
    return mean, sem, noise, systematic


def test_point_light_sphere_indirect_level_and_uniformity():
    sphere, _lamp, area = _sphere("POINT")
    mean, sem, noise, systematic = _two_seed_stats(sphere)
    expected = _indirect_expected(POWER, area)
    # 2 % is the brief's budget; the Monte Carlo standard error of the mean is ~0.1 % at
    # 512 samples x ~2500 texels x 2 seeds (printed), so 2 % is > 10 sigma of noise and
    # only a real bias (bounce limit, clamping, wrong light power) can fail it.
    assert mean == pytest.approx(expected, rel=0.02)
    assert sem < 0.005
    # Uniformity: beyond noise, texels may differ by at most 1.5 % rms. The indirect field
    # of a true sphere is exactly uniform; facets of a 1280-triangle icosphere perturb it
    # far less than the ~2 % cos^3 variation of the DIRECT light across one facet, while a
    # seam, a leak or texels baked from the wrong face would show as several percent. The
    # estimate of the systematic part is itself uncertain by ~noise^2 * sqrt(2/N) in
    # variance, i.e. ~0.3 % rms here.
    assert systematic < 0.015
    # And the raw per-texel spread is what 512 samples give (measured 1.5-2 %), not more.
    assert noise < 0.05


def test_point_light_sphere_direct_conserves_flux():
    # The direct irradiance of a point light at the centre integrates to exactly P over
    # the closed mesh, so its area mean is P / A_mesh. Smart UV Project + Pack Islands keep
    # one texel density for all islands, so the texel mean is the area mean up to the
    # sampling of a ~2 % smooth variation on a 64^2 grid (well under 1 %).
    sphere, _lamp, area = _sphere("POINT")
    rgb, covered = cycles_bake([sphere], UV, RES, RES, samples=64, pass_filter=("DIRECT",))
    level = float(rgb[covered].mean())
    assert level == pytest.approx(POWER / area / math.pi, rel=0.01)


def test_area_light_sphere_indirect_level():
    # docs/physics.md: a square area light of power P emits P (one-sided). Same 2 % budget as
    # the point light; its texel noise is ~1.5x larger, the sem still ~0.1 %.
    sphere, _lamp, area = _sphere("AREA")
    mean, sem, _noise, systematic = _two_seed_stats(sphere)
    assert mean == pytest.approx(_indirect_expected(POWER, area), rel=0.02)
    assert sem < 0.005


def test_spot_light_flux_matches_cone_fraction():
    # docs/physics.md: a spot of size theta and blend 0 emits P (1 - cos(theta / 2)) / 2,
    # derived here from the lamp itself (0.0670 P for the 60 deg spot of
    # scenes.closed_sphere; the shared table this was first checked against quoted that
    # formula rounded, as 0.0675 P).
    sphere, lamp, area = _sphere("SPOT")
    assert lamp.data.spot_blend == 0.0  # the closed form holds for a hard cone edge
    mean, sem, _noise, _systematic = _two_seed_stats(sphere)
    fraction = (1.0 - math.cos(lamp.data.spot_size / 2.0)) / 2.0
    ratio = mean / _indirect_expected(POWER, area)
    print(f"spot flux measured {ratio:.5f} P, formula {fraction:.5f} P, sem {sem:.3%}")
    # The spot lights a cap only, so the texel noise is larger (~5 %) than for the point
    # light; the standard error of the mean stays ~0.3 %, so 2 % is still > 5 sigma.
    assert ratio == pytest.approx(fraction, rel=0.02)


def _rasterised_coverage(ob, uv_map, width, height):
    """Independent numpy reference of which texel centres ((x+0.5)/W, (y+0.5)/H) fall
    inside a UV triangle of ``ob`` (row y = 0 at v = 0)."""
    mesh = ob.data
    mesh.calc_loop_triangles()
    tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("loops", tris)
    uv = np.empty(len(mesh.loops) * 2, dtype=np.float64)
    mesh.uv_layers[uv_map].data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)[tris].reshape(-1, 3, 2)
    ys, xs = np.mgrid[0:height, 0:width]
    p = np.stack([(xs.ravel() + 0.5) / width, (ys.ravel() + 0.5) / height], axis=1)
    covered = np.zeros(p.shape[0], dtype=bool)
    for a, b, c in uv:
        def edge(u, v):
            return (v[0] - u[0]) * (p[:, 1] - u[1]) - (v[1] - u[1]) * (p[:, 0] - u[0])
        e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
        covered |= ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
    return covered.reshape(height, width)


def test_coverage_mask_matches_uv_rasterisation():
    sphere, _lamp, _area = _sphere("POINT")
    rgb, covered = cycles_bake([sphere], UV, RES, RES, samples=16)
    reference = _rasterised_coverage(sphere, UV, RES, RES)
    # Texel centres lying exactly on a shared UV edge may go either way; allow 1 % of
    # the covered texels to differ, far fewer than a flipped or transposed image would.
    mismatch = int(np.count_nonzero(covered != reference))
    assert mismatch <= 0.01 * reference.sum(), mismatch
    assert reference.sum() > 0.25 * RES * RES  # the layout is not degenerate
    # Uncovered texels are the clear value, covered ones were lit.
    assert np.all(rgb[~covered] == 0.0)
    assert np.all(rgb[covered] > 0.0)


def _scene_state():
    scene = bpy.context.scene
    mats = {}
    for mat in bpy.data.materials:
        tree = mat.node_tree
        mats[mat.name] = (
            sorted((n.name, n.bl_idname) for n in tree.nodes),
            sorted((l.from_node.name, l.from_socket.identifier, l.to_node.name,
                    l.to_socket.identifier) for l in tree.links),
            tree.nodes.active.name if tree.nodes.active else None)
    return {
        "materials": mats,
        "images": sorted(i.name for i in bpy.data.images),
        "slots": {ob.name: [s.material.name if s.material else None
                            for s in ob.material_slots] for ob in bpy.data.objects},
        "selected": sorted(ob.name for ob in bpy.context.view_layer.objects if ob.select_get()),
        "active": getattr(bpy.context.view_layer.objects.active, "name", None),
        "engine": scene.render.engine,
        "cycles": {k: getattr(scene.cycles, k) for k in
                   ("samples", "max_bounces", "diffuse_bounces", "seed", "device",
                    "sample_clamp_indirect", "use_denoising")},
        "bake": (scene.render.bake.margin, scene.render.bake.use_clear),
    }


def test_bake_leaves_scene_as_it_was():
    scenes.reset()
    made = scenes.cornell_box()
    meshes = [ob for ob in made.values() if ob.type == "MESH"]
    bare = made["ShortBox"]
    bare.data.materials.clear()  # one object without material: the baker adds a temporary one
    scenes.uv_unwrap_simple(meshes, UV, 32)
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_EEVEE" if "BLENDER_EEVEE" in {
        e.identifier for e in scene.render.bl_rna.properties["engine"].enum_items} \
        else scene.render.engine
    made["Floor"].select_set(True)
    bpy.context.view_layer.objects.active = made["Camera"]
    before = _scene_state()
    rgb, covered = cycles_bake(meshes, UV, 32, 32, samples=4, pass_filter=("DIRECT", "INDIRECT"))
    assert covered.any() and np.isfinite(rgb).all()
    assert _scene_state() == before
