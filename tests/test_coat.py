"""The Principled BSDF's dielectric coat in the photons' bounce (issue 9): a photon
arriving at incidence mu on a Principled surface (Specular IOR Level > 0) reflects
base (1 - E_avg) + E(mu), E(mu) the layer's albedo for that incidence (ggx.coat_table),
as Cycles' layering does (benchmarks/coat_albedo.py measures it). Checked here: the table
against analytic limits, the tracer's albedo per incidence (both ray casters, Russian
roulette, textures) against Cycles' own single-bounce albedo, and which materials get
a coat at all."""
import importlib.util
import math
import pathlib
import sys

import bpy
import numpy as np
import pytest

from photon_gather.engine import bake_run
from photon_gather.engine import ggx
from photon_gather.engine import lights as L
from photon_gather.engine import photon_tracing as pt
from photon_gather.engine import raycast
from photon_gather.operators import shaders
from support.meshes import cube
from support.trace_scenes import make_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _coat_benchmark():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("coat_albedo", ROOT / "benchmarks" / "coat_albedo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("coat_albedo", module)
    spec.loader.exec_module(module)
    return sys.modules["coat_albedo"]


# --------------------------------------------------------------------------------------
# The table

def test_a_smooth_coat_reflects_the_dielectric_fresnel():
    """At roughness 0.01 (alpha 1e-4) the layer is a mirror: E(mu) is the Fresnel
    reflectance of IOR 1.5 at mu (no masking, no multiple scattering). 5e-4: the
    microfacet spread at alpha 1e-4 moves F and G2 by < 1e-4 even at the grid's most
    grazing mu (1/64; measured 2e-5)."""
    row = ggx.principled_coat(0.01, 1.5, 0.5)
    fresnel = ggx.fresnel_dielectric(ggx.MU_GRID, 1.5)
    np.testing.assert_allclose(row[ggx.COAT_E], fresnel, atol=5e-4)
    # F0 of IOR 1.5 is 0.04 (Specular IOR Level 0.5 keeps the IOR's own F0).
    assert abs(row[ggx.COAT_E][-1] - 0.04) < 1e-3


def test_a_white_coat_keeps_all_the_light():
    """Fresnel 1 (f0 = 1): the multiple-scattering scale gives back what the single
    scattering lobe loses between its microfacets (40 % at roughness 1), so the
    cosine-weighted albedo is 1 (Kulla and Conty's F_ms = 1 makes it exact). 2e-3: the
    scale is read off a 32-point table of E1(mu) at each sample's outgoing cosine
    (measured within 2e-4). Per incidence it is not 1: Cycles scales the lobe at the
    outgoing side only, so at roughness 1 grazing light comes back twice over and
    light at normal incidence 0.77 (what the photons then carry too)."""
    for alpha in (0.04, 0.25, 1.0):
        row = ggx.coat_table(1.5, 1.0, alpha)
        assert abs(row[ggx.COAT_AVG] - 1.0) < 2e-3, (alpha, row[ggx.COAT_AVG])


def test_no_coat_where_the_layer_reflects_nothing():
    """Specular IOR Level 0 (or IOR 1): Lambertian, no table."""
    assert ggx.principled_coat(0.5, 1.5, 0.0) is None
    assert ggx.principled_coat(0.5, 1.0, 0.5) is None


# --------------------------------------------------------------------------------------
# The tracer's albedo per incidence

SUN = 2.0        # W/m^2 on a plane facing the sun
RADIUS = 0.75    # the sun's disc (scene radius): covers the 1 x 1 plane's shadow at any angle


def _probe_scene(base, roughness, tracer="AUTO", texture=False, layers=None, reading=None):
    """A 1 x 1 m coated plane at z = 0 (not baked) inside a closed 4 m box of albedo 0
    that receives everything it reflects (baked, one texel per triangle), as the
    Cycles probe of benchmarks/coat_albedo.py."""
    bv, bf = cube(4.0, (-2.0, -2.0, -2.0))
    pv = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], float)
    verts = np.concatenate([bv, pv])
    faces = np.concatenate([bf[:, ::-1], np.array([[0, 1, 2], [0, 2, 3]]) + len(bv)])
    scene = make_scene(verts, faces, 0.0, center=np.zeros(3), radius=RADIUS)
    scene.tracer = tracer
    scene.tri_albedo[-2:] = 1.0 if texture else base
    scene.tri_image[-2:] = -1
    if layers is None:
        layers = ggx.principled_layers((base,) * 3, roughness, 1.5, 0.5)
    scene.coats = np.asarray(layers)[None]
    scene.tri_coat = np.full(len(faces), -1, np.int64)
    scene.tri_coat[-2:] = 0
    if reading is not None:  # the plane's own reading (it is not baked here: a no-op)
        scene.readings = np.asarray(ggx.layer_row(reading, 0.0))[None]
        scene.tri_reading = scene.tri_coat.copy()
    if texture:
        scene.textures = [np.full((2, 2, 3), base, np.float32)]
        scene.tri_texture = np.full(len(faces), -1, np.int32)
        scene.tri_texture[-2:] = 0
        scene.tri_texture_uv = np.zeros((len(faces), 3, 2), np.float32)
    return scene


def _sun(theta_deg):
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return L.Light("Sun", "SUN", (SUN,) * 3,
                   matrix_world=(1, 0, 0, 0, 0, c, -s, 0, 0, s, c, 0, 0, 0, 0, 1))


def _tracer_albedo(scene, theta, photons, seed=3):
    """(the plane's albedo at theta from what the box received after one reflection,
    its standard error, the result). Every photon deposits at most once (the box
    absorbs), so the received flux is a sum of N independent terms x_i (0 for most):
    its variance is sum x_i^2 - (sum x_i)^2 / N, from the deposits' squared luminance
    (TraceResult.flux_sq; the sun is grey, so luminance = each channel)."""
    res = pt.trace(scene, [_sun(theta)], [], photons, 4, seed, store_first_hit=False)
    received = SUN * math.cos(math.radians(theta))
    total = float(res.deposited_by_bounce[1, 0])
    var = float(res.flux_sq[0].sum()) - total ** 2 / photons
    return total / received, math.sqrt(max(var, 0.0)) / received, res


ANGLES = (0.0, 45.0, 70.0, 85.0)


@pytest.mark.parametrize("base", [0.0, 0.5])
def test_tracer_albedo_per_incidence_matches_cycles(base):
    """The photons' single-bounce albedo of a Principled plane (roughness 0.5, Specular
    IOR Level 0.5) lit by a sun at theta, against Cycles' (the same probe: the box's
    INDIRECT bake, two seeds of 256 samples, cached in benchmarks/cache): base 0 is the
    layer alone, base 0.5 both layers. The fold of every incidence into one albedo that
    the bounce used before, base (1 - E_avg) + E_avg, is off by 4.5 % at 0 deg and 19 %
    at 85 deg (base 0.5), by 60 % and 67 % for the layer alone.

    Tolerance: 1.5 % of Cycles' value for the model (benchmarks/coat_albedo.py: within
    0.8 % at roughness 0.5, its largest elsewhere 1.4-1.5 % at normal incidence), plus
    4 standard errors of the photons' sum (from its second moment) and of Cycles' two
    halves combined."""
    coat = _coat_benchmark()
    scene = _probe_scene(base, 0.5)
    for theta in ANGLES:
        ref, ref_sd, _ = coat.cycles_albedo(theta, base, 0.5, 0.5)
        ours, sd, _ = _tracer_albedo(scene, theta, 400_000)
        tol = 0.015 * ref + 4 * math.hypot(sd, ref_sd)
        assert abs(ours - ref) < tol, (theta, base, ours, ref, tol)


def test_textured_base_gets_the_coat_too():
    """A texture of 0.5 under albedo 1 bounces as a base colour of 0.5: the same
    photons, the same deposits."""
    plain = _tracer_albedo(_probe_scene(0.5, 0.5), 70.0, 100_000)[2]
    textured = _tracer_albedo(_probe_scene(0.5, 0.5, texture=True), 70.0, 100_000)[2]
    assert np.array_equal(plain.flux[0], textured.flux[0])
    assert np.array_equal(plain.deposited_by_bounce, textured.deposited_by_bounce)


@pytest.mark.skipif(not raycast.embree_available(), reason="embreex does not load here")
def test_both_tracers_bounce_the_coat_the_same_way():
    """Only the cast differs between Embree and the BVHTree: for one seed both give the
    coated plane the same photons, deposits and bounce account (a ray on the plane's
    diagonal could fall to the other triangle, with the same coat: no flux moves), and
    each is deterministic."""
    runs = {t: [_tracer_albedo(_probe_scene(0.5, 0.5, tracer=t), 70.0, 100_000, seed=5)[2]
                for _ in range(2)] for t in ("EMBREE", "BVHTREE")}
    for t, (a, b) in runs.items():
        assert a.tracer == t
        assert np.array_equal(a.flux[0], b.flux[0]) and np.array_equal(
            a.deposited_by_bounce, b.deposited_by_bounce), t
    e, b = runs["EMBREE"][0], runs["BVHTREE"][0]
    np.testing.assert_allclose(e.deposited_by_bounce, b.deposited_by_bounce, rtol=1e-9)
    np.testing.assert_allclose(e.flux[0], b.flux[0], rtol=1e-9, atol=0)


# --------------------------------------------------------------------------------------
# Which materials carry a coat

def _principled(name, **inputs):
    mat = bpy.data.materials.new(name)
    p = mat.node_tree.nodes["Principled BSDF"]
    for key, value in inputs.items():
        p.inputs[key].default_value = value
    return mat


@pytest.mark.usefixtures("fresh_blender_scene")
def test_only_a_dielectric_principled_layer_is_a_coat():
    """Blender's default Principled (Specular IOR Level 0.5) gets the table of its
    roughness and IOR; Specular IOR Level 0, a Diffuse BSDF, metals and glass get none,
    so a Lambertian scene traces exactly as before (no coats in the TraceScene)."""
    from devkit import scenes
    table = shaders.MaterialTable(set())
    default = _principled("Default", Roughness=0.5)
    rows = {m.name: table.infos[table.index(m)] for m in (
        default, scenes.make_material("Lambert", 0.7),
        scenes.make_material("Diffuse", 0.7, shader="DIFFUSE"),
        _principled("Chrome", Metallic=1.0), _principled("Glass", **{"Transmission Weight": 1.0}))}
    np.testing.assert_array_equal(rows["Default"].coat,
                                  ggx.principled_layers((0.8,) * 3, 0.5, 1.5, 0.5))
    assert rows["Default"].albedo == pytest.approx((0.8, 0.8, 0.8))  # the base, unfolded
    for name in ("Lambert", "Diffuse", "Chrome", "Glass"):
        assert rows[name].coat is None, name
    lambert = [rows["Lambert"], rows["Diffuse"]]
    assert bake_run._coats(lambert, np.array([0, 1, 1])) == {}
    coats = bake_run._coats([rows["Lambert"], rows["Default"]], np.array([0, 1, 1, 0]))
    np.testing.assert_array_equal(coats["tri_coat"], [-1, 0, 0, -1])
    assert coats["coats"].shape == (1, 2, 3, ggx.MU_GRID.size)


# --------------------------------------------------------------------------------------
# The Coat and the Oren-Nayar base (Diffuse Roughness), session 15

LAYERED = {
    # name: (Principled inputs beyond base / Roughness 1 / Specular IOR Level 0, layers)
    "coat": ({"Coat Weight": 1.0, "Coat Roughness": 0.3},
             dict(coat_weight=1.0, coat_roughness=0.3)),
    "coat+specular": ({"Coat Weight": 1.0, "Coat Roughness": 0.3, "Specular IOR Level": 0.5},
                      dict(coat_weight=1.0, coat_roughness=0.3)),
    "oren-nayar": ({"Diffuse Roughness": 1.0}, dict(diffuse_roughness=1.0)),
    # Sheen Roughness 0.33 and 0.62 lie between the measured table's rows (0.05 apart).
    "sheen": ({"Sheen Weight": 1.0, "Sheen Roughness": 0.33},
              dict(sheen_weight=1.0, sheen_roughness=0.33)),
    "sheen+coat": ({"Sheen Weight": 0.7, "Sheen Roughness": 0.62, "Coat Weight": 1.0,
                    "Coat Roughness": 0.3},
                   dict(sheen_weight=0.7, sheen_roughness=0.62, coat_weight=1.0,
                        coat_roughness=0.3)),
}


@pytest.mark.parametrize("case,base", [(c, b) for c in sorted(LAYERED) for b in (0.0, 0.5)
                                       if not (c == "oren-nayar" and b == 0.0)])
def test_layered_albedo_per_incidence_matches_cycles(case, base):
    """The single-bounce albedo of a Principled plane with a Coat (roughness 0.3), a Coat
    over the specular layer, or an Oren-Nayar base (Diffuse Roughness 1), against
    Cycles' own (the box probe of benchmarks/coat_albedo.py, two seeds of 256 samples).
    Before session 15 the bounce ignored the Coat and the Diffuse Roughness: the Coat
    alone (base 0) reflected nothing instead of Cycles' 0.040-0.155, and the
    Oren-Nayar plane (base 0.5) reflected 0.5 where Cycles reflects 0.414 at 0 degrees.

    Tolerance: 1.5 % of Cycles' value plus 4 standard errors, as for the specular layer
    above (the coat's E(mu) is the same table at the coat's IOR and roughness; at 70
    degrees the model and Cycles differ by 1.7 % of the coat alone, 0.003 absolute, so
    the base-0 coat cases add 0.004 absolute), at 0, 45 and 70 degrees (at 85 a
    roughness-0.3 lobe lights few box texels: Cycles' two seeds differ by 0.04). A black
    Oren-Nayar base reflects nothing: that case is base 0.5 only."""
    inputs, layers = LAYERED[case]
    level = inputs.get("Specular IOR Level", 0.0)
    inputs = {k: v for k, v in inputs.items() if k != "Specular IOR Level"}
    coat = _coat_benchmark()
    row = ggx.principled_layers((base,) * 3, 1.0, 1.5, level, **layers)
    scene = _probe_scene(base, 1.0, layers=row)
    for theta in ANGLES[:3]:
        ref, ref_sd, _ = coat.cycles_albedo(theta, base, 1.0, level, inputs=inputs)
        ours, sd, _ = _tracer_albedo(scene, theta, 400_000)
        tol = 0.015 * ref + 4 * math.hypot(sd, ref_sd) + (0.004 if base == 0.0 else 0.0)
        print(f"{case} base {base} theta {theta:.0f}: ours {ours:.4f} Cycles {ref:.4f}")
        assert abs(ours - ref) < tol, (case, theta, base, ours, ref, tol)


def _own_reading(theta, base, sigma, samples=64):
    """Cycles' DIFFUSE DIRECT bake of the probe plane (Diffuse Roughness ``sigma``) under
    the sun at theta, over E/pi = cos(theta)/pi: the factor its bake reads."""
    coat = _coat_benchmark()
    _, plane = coat.build_probe(theta, base, 1.0, 0.0, 4, {"Diffuse Roughness": sigma})
    return float(_plane_reading(plane, theta, samples).mean())


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("base,sigma", [(0.5, 1.0), (0.8, 0.5)])
def test_oren_nayar_reading_matches_cycles_bake(base, sigma):
    """What Cycles' DIFFUSE bake reads of an Oren-Nayar plane over E/pi (it looks along
    the normal): 0.844 / 0.832 / 0.805 at 0 / 45 / 70 degrees for base 0.5 and Diffuse
    Roughness 1, where the bake held 1 before session 15. A sun is exact (no sampling
    noise in the direct term of a delta light, one texel the same as the next), so the
    model (ggx.oren_nayar_reading, linear on MU_GRID) must agree within 0.3 %: its
    interpolation between the 32 grid cosines moves it by < 1e-3."""
    reading = ggx.oren_nayar_reading((base,) * 3, sigma)
    for theta in (0.0, 45.0, 70.0):
        ref = _own_reading(theta, base, sigma)
        ours = float(np.interp(math.cos(math.radians(theta)), ggx.MU_GRID, reading[0]))
        print(f"base {base} sigma {sigma} theta {theta:.0f}: ours {ours:.4f} Cycles {ref:.4f}")
        assert ours == pytest.approx(ref, rel=3e-3), (theta, ours, ref)


def test_layers_reduce_to_the_specular_layer_alone():
    """No Coat, Diffuse Roughness 0: the layer row is the specular layer's model,
    base (1 - E_avg) + E(mu), exactly; a Lambertian Principled has none."""
    row = ggx.principled_layers((0.5,) * 3, 0.5, 1.5, 0.5)
    spec = ggx.principled_coat(0.5, 1.5, 0.5)
    np.testing.assert_allclose(row[ggx.LAYER_K], 1.0 - spec[ggx.COAT_AVG], rtol=0, atol=2e-3)
    np.testing.assert_allclose(row[ggx.LAYER_S], np.broadcast_to(spec[ggx.COAT_E], (3, 32)))
    assert ggx.principled_layers((0.5,) * 3, 1.0, 1.5, 0.0) is None


def test_a_white_oren_nayar_base_keeps_all_the_light():
    """Cycles' compensation term makes a white Oren-Nayar surface reflect everything at
    every incidence (1e-9: the formula is exact for rho = 1); a grey one less than
    Lambert's (0.414 at normal incidence for 0.5 at roughness 1)."""
    k = ggx.oren_nayar_bounce((1.0, 1.0, 1.0), 1.0)
    np.testing.assert_allclose(k, 1.0, atol=1e-9)
    assert 0.5 * ggx.oren_nayar_bounce((0.5,) * 3, 1.0)[0, -1] == pytest.approx(0.4138, abs=1e-3)


def _layered_room(lighting, setup, samples=256):
    """The closed room of tests/support (walls Principled, base 0.6), its wall material
    changed by ``setup(room)``, lit by a 0.5 m area light under the ceiling; Cycles' bake
    of the room (64 bounces: albedo 0.6 loses < 1e-14 beyond) then ours, 1M photons,
    48^2, through the same layout. Returns (energy ratio, relative RMSE, warnings)."""
    from support import bake_helpers as bh
    room, block = bh.closed_room(albedo=0.6)
    setup(room)
    bh.make_light("AREA", location=(-0.3, -0.2, 1.9), power=200.0, size=0.5)
    ratio, rmse, n, job = bh.room_against_cycles(room, [room, block], 48, lighting, samples)
    assert n > 400, n
    return ratio, rmse, set(job.warnings)


def _walls(room, **inputs):
    p = room.data.materials[0].node_tree.nodes["Principled BSDF"]
    for name, value in inputs.items():
        p.inputs[name].default_value = value


@pytest.mark.usefixtures("fresh_blender_scene")
@pytest.mark.parametrize("case", ["coat", "oren-nayar", "diffuse-bsdf", "sheen",
                                  "mixed-principled"])
def test_layered_room_matches_cycles(case):
    """A closed room whose walls carry a Coat (Coat Weight 1, Blender's Coat Roughness
    0.03), an Oren-Nayar base (Diffuse Roughness 1), a coloured Diffuse BSDF of
    Roughness 0.7 (FULL), a Sheen (Weight 1, Blender's Roughness 0.5), or a Mix Shader
    (Fac 0.4) of two default Principled BSDFs (Specular IOR Level 0.5), the second
    coated, against Cycles. Before session 15 (the walls baked as Lambertian of their
    base colour, read as E/pi; the mix's layers left out): energy 0.929 / 1.505 / 1.235 /
    0.902 / 0.894, RMSE 14.0 % / 51.9 % / 24.9 % / 11.0 % / 15.1 %; now (this test,
    2026-12-17): 1.009 / 0.995 / 1.001 / 1.004 / 1.011, RMSE 11.9 % / 5.8 % / 2.7 % /
    5.0 % / 10.1 % (the Lambertian room
    4.8 % INDIRECT, 3.1 % FULL; the Coat's RMSE is Cycles' own noise on its sharp
    reflections of the lamp: two 256-sample Cycles bakes of it differ by 17.6 %).

    Tolerance: energy within 2.5 % (issue 9's 2 % plus the photons' and Cycles' noise on
    474 texels, ~0.5 %); RMSE below 1.5x what was measured (the noise of one seed)."""
    setups = {
        "coat": ("INDIRECT", lambda room: _walls(room, **{"Coat Weight": 1.0}), 0.18),
        "oren-nayar": ("INDIRECT", lambda room: _walls(room, **{"Diffuse Roughness": 1.0}),
                       0.09),
        "diffuse-bsdf": ("FULL", _diffuse_bsdf_walls, 0.045),
        "sheen": ("INDIRECT", lambda room: _walls(room, **{"Sheen Weight": 1.0}), 0.08),
        "mixed-principled": ("INDIRECT", _mixed_walls, 0.15),
    }
    lighting, setup, rmse_bound = setups[case]
    ratio, rmse, warnings = _layered_room(lighting, setup)
    print(f"{case}: energy {ratio:.4f}, RMSE {rmse:.3f}")
    assert ratio == pytest.approx(1.0, abs=0.025), case
    assert rmse < rmse_bound, case


def _diffuse_bsdf_walls(room):
    from devkit import scenes
    mat = scenes.make_material("Wall", (0.8, 0.5, 0.3), "DIFFUSE")
    next(n for n in mat.node_tree.nodes if n.type == "BSDF_DIFFUSE").inputs["Roughness"] \
        .default_value = 0.7
    room.data.materials[0] = mat


@pytest.mark.usefixtures("fresh_blender_scene")
def test_layers_the_bake_does_not_follow_are_named():
    """Subsurface and Thin Film are not followed (a closed room, walls base 0.6, at
    weight 1 / 500 nm: energy 1.10 / 1.09 of Cycles'; a closed Subsurface block in the
    Lambertian room: the room within 0.6 %, the block's own lightmap 11 % RMSE; `/tmp`
    probes, 2026-12-17); the bake names them, once per material, and bakes the rest.
    The Sheen is followed (not named)."""
    table = shaders.MaterialTable(set())
    sheen = _principled("Velvet", **{"Sheen Weight": 1.0, "Subsurface Weight": 0.5})
    film = _principled("Film", **{"Thin Film Thickness": 500.0})
    plain = _principled("Plain")
    for m in (sheen, film, plain):
        table.index(m)
    text = " | ".join(sorted(table.warnings))
    assert "'Velvet': its Subsurface is baked as a diffuse surface" in text, text
    assert "'Film': its Thin Film is not followed" in text, text
    assert "'Plain'" not in text, text
    # The Coat and Diffuse Roughness are followed, not named.
    coated = _principled("Varnish", **{"Coat Weight": 1.0, "Diffuse Roughness": 0.5,
                                       "Sheen Weight": 0.3})
    info = table.infos[table.index(coated)]
    assert info.coat is not None and info.reading is not None and info.oren is not None
    assert "Varnish" not in " | ".join(table.warnings)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_sheen_reading_matches_cycles_bake():
    """Cycles counts the Sheen as a diffuse closure in its DIFFUSE pass, with a colour of
    its own: the bake of a sheen surface is not E/pi (base 0.5, Sheen Weight 1, Roughness
    0.5: 0.975 at 0 degrees, 1.012 at 60; the sheen alone 0.32 and 1.33). A tinted sheen
    at a roughness between the measured table's rows (0.42; Weight 0.8, Tint (1, 0.6,
    0.3)) over a dark coloured base (0.3, 0.15, 0.05: there the sheen's share of the
    reading is largest), per channel, against the plane's own
    Cycles bake: within 1.5 % (the table's roughness and angle interpolation; a sun's
    direct term has no sampling noise)."""
    base = (0.3, 0.15, 0.05)
    inputs = {"Sheen Weight": 0.8, "Sheen Roughness": 0.42, "Sheen Tint": (1.0, 0.6, 0.3, 1.0)}
    reading = ggx.sheen_reading(base, 0.8, 0.42, (1.0, 0.6, 0.3))
    for theta in (0.0, 45.0, 70.0):
        coat = _coat_benchmark()
        _, plane = coat.build_probe(theta, 0.5, 1.0, 0.0, 4, inputs)
        plane.data.materials[0].node_tree.nodes["Principled BSDF"].inputs["Base Color"] \
            .default_value = base + (1.0,)
        ref = _plane_reading(plane, theta)
        ours = np.array([np.interp(math.cos(math.radians(theta)), ggx.MU_GRID, reading[c])
                         for c in range(3)])
        print(f"sheen theta {theta:.0f}: ours {np.round(ours, 4)} Cycles {np.round(ref, 4)}")
        np.testing.assert_allclose(ours, ref, rtol=0.015)


def _plane_reading(plane, theta, samples=64):
    """The probe plane's own DIFFUSE DIRECT bake over E/pi, per channel."""
    from devkit.cycles_bake import cycles_bake
    mesh = plane.data
    uv = mesh.uv_layers.new(name="Own")
    for loop in mesh.loops:
        v = mesh.vertices[loop.vertex_index].co
        uv.data[loop.index].uv = (v.x + 0.5, v.y + 0.5)
    rgb, covered = cycles_bake([plane], "Own", 8, 8, samples=samples, pass_filter=("DIRECT",))
    return rgb[covered].mean(axis=0).astype(np.float64) / (math.cos(math.radians(theta)) / math.pi)


def _mixed_walls(room):
    """The walls a Mix Shader (Fac 0.4) of a default Principled (0.6 grey) and a coated
    one (0.5, 0.45, 0.4)."""
    from support import bake_helpers as bh
    mat, out = bh.empty_material("TwoLayer")
    tree = mat.node_tree
    a, b = tree.nodes.new("ShaderNodeBsdfPrincipled"), tree.nodes.new("ShaderNodeBsdfPrincipled")
    a.inputs["Base Color"].default_value = (0.6, 0.6, 0.6, 1.0)
    b.inputs["Base Color"].default_value = (0.5, 0.45, 0.4, 1.0)
    b.inputs["Coat Weight"].default_value = 1.0
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.4
    tree.links.new(a.outputs[0], mix.inputs[1])
    tree.links.new(b.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    room.data.materials[0] = mat
    return mat


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_mix_of_principled_bsdfs_keeps_their_layers():
    """A Mix Shader of two identical Principled BSDFs has the single one's layer row
    (1e-12: K is weighted by equal colours, S by weights summing to 1); a Mix with a
    Diffuse BSDF at Fac 0.25 has three quarters of the Principled's S, its K between
    the Principled's and 1, nearer the Principled's as its colour is brighter."""
    table = shaders.MaterialTable(set())

    def mix(fac, first, second):
        from support import bake_helpers as bh
        mat, out = bh.empty_material("Mixed")
        tree = mat.node_tree
        nodes = []
        for kind, colour in (first, second):
            node = tree.nodes.new(kind)
            node.inputs[0].default_value = colour + (1.0,)
            nodes.append(node)
        m = tree.nodes.new("ShaderNodeMixShader")
        m.inputs["Fac"].default_value = fac
        tree.links.new(nodes[0].outputs[0], m.inputs[1])
        tree.links.new(nodes[1].outputs[0], m.inputs[2])
        tree.links.new(m.outputs[0], out.inputs["Surface"])
        return table.infos[table.index(mat)]

    grey = (0.6, 0.6, 0.6)
    single = table.infos[table.index(_principled("Single", **{"Base Color": grey + (1.0,)}))]
    same = mix(0.3, ("ShaderNodeBsdfPrincipled", grey), ("ShaderNodeBsdfPrincipled", grey))
    np.testing.assert_allclose(same.coat, single.coat, rtol=0, atol=1e-12)
    half = mix(0.75, ("ShaderNodeBsdfPrincipled", (0.8, 0.8, 0.8)), ("ShaderNodeBsdfDiffuse", (0.4, 0.4, 0.4)))
    p = ggx.principled_layers((0.8,) * 3, 0.5, 1.5, 0.5)
    np.testing.assert_allclose(half.coat[ggx.LAYER_S], 0.25 * p[ggx.LAYER_S], atol=1e-12)
    k = half.coat[ggx.LAYER_K]
    expected = (0.25 * 0.8 * p[ggx.LAYER_K] + 0.75 * 0.4) / (0.25 * 0.8 + 0.75 * 0.4)
    np.testing.assert_allclose(k, expected, atol=1e-12)


def test_the_hit_table_leaves_the_scenes_albedo_alone():
    """The hit table folds a layered triangle's K into its own copy of the albedo: the
    TraceScene's array stays the base colour, so a second TraceScene sharing it
    (dataclasses.replace, as benchmarks/throughput.py makes one per tracer) traces the
    same photons. Before session 15 the fold scaled the shared array in place, so each
    new TraceScene scaled it again (the default Principled room's base 0.6 read 0.530
    in the second: 0.94 twice)."""
    import dataclasses
    scene = _probe_scene(0.5, 0.5)
    before = np.array(scene.tri_albedo, copy=True)
    first = _tracer_albedo(scene, 45.0, 50_000)[2]
    np.testing.assert_array_equal(scene.tri_albedo, before)
    again = _tracer_albedo(dataclasses.replace(scene), 45.0, 50_000)[2]
    assert np.array_equal(first.flux[0], again.flux[0])
    assert np.array_equal(first.deposited_by_bounce, again.deposited_by_bounce)


def test_both_lookups_of_a_layer_row_agree():
    """A Principled default's row (K the same at every incidence, S grey) is looked up
    the fast way (base x K in the hit table, S alone); an Oren-Nayar or tinted one
    through ggx.layer_lookup. Both give base K(mu) + S(mu): a plane of each traced with
    the row forced onto the general path reflects the same photons (1e-12)."""
    import dataclasses
    for row in (ggx.principled_layers((0.5,) * 3, 0.5, 1.5, 0.5),
                ggx.principled_layers((0.5,) * 3, 0.5, 1.5, 0.5, coat_weight=1.0,
                                      coat_tint=(1.0, 0.7, 0.4))):
        scene = _probe_scene(0.5, 0.5, layers=row)
        fast = _tracer_albedo(scene, 60.0, 50_000)[2]
        slow_scene = dataclasses.replace(scene)
        table = pt._hit_table(slow_scene)
        table.albedo[:] = np.asarray(slow_scene.tri_albedo).reshape(-1, 3)
        table.layer_fast[:] = False
        slow = _tracer_albedo(slow_scene, 60.0, 50_000)[2]
        np.testing.assert_allclose(slow.deposited_by_bounce, fast.deposited_by_bounce,
                                   rtol=1e-12, atol=0)


# --------------------------------------------------------------------------------------
# Emission under the coat (session 16)

def _coated_glow(tint, weight):
    """A Principled emitter (black base, no specular layer, emission 10) under a Coat of
    ``weight`` tinted ``tint``: (material, its Principled node)."""
    from devkit import scenes
    mat = scenes.make_material("CoatedGlow", (0.0, 0.0, 0.0))
    node = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    for name, value in (("Emission Color", (1.0, 1.0, 1.0, 1.0)), ("Emission Strength", 10.0),
                        ("Specular IOR Level", 0.0), ("Coat Weight", weight),
                        ("Coat Tint", (*tint, 1.0))):
        node.inputs[name].default_value = value
    return mat, node


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_coat_tint_dims_the_emission_as_cycles_does():
    """Cycles emits a Principled BSDF's light under its coat: through a Coat Tint it
    leaves dimmed, as tint^d along its path through the coat; an untinted coat does not
    dim it. A 0.5 m panel 1 m over a 20 x 20 m floor, Cycles' DIRECT bake of the floor
    (512 samples, 64^2): the floor's light with the coat over its light without, per
    channel, against shaders.coat_tint_emission (tint (0.5, 0.7, 0.9) at weight 1 and
    0.5; untinted at weight 1). Measured: 0.453 / 0.665 / 0.886 against 0.453 / 0.665 /
    0.886 (weight 1). Tolerance 1.5 %: the floor misses the light leaving within 6
    degrees of the panel's plane (~1 % of it, the most dimmed) and Cycles' noise over
    4,096 texels (~0.2 %)."""
    import bmesh
    from devkit import scenes
    from devkit.cycles_bake import cycles_bake
    from support import bake_helpers as bh
    from photon_gather.engine.errors import Warnings
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=10.0)
    floor = scenes._object_from_bmesh("Floor", bm, scenes.make_material("Floor", 0.5))
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.25)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bmesh.ops.translate(bm, vec=(0.0, 0.0, 1.0), verts=bm.verts)
    mat, node = _coated_glow((1.0, 1.0, 1.0), 0.0)
    scenes._object_from_bmesh("Glow", bm, mat)
    bh.configure(resolution=64, uv_source="GENERATE")
    bh.select_only([floor])
    assert bpy.ops.photon_gather.unwrap() == {"FINISHED"}

    def floor_light():
        ref, _ = cycles_bake([floor], "PhotonLightmap", 64, 64, samples=512,
                             pass_filter=("DIRECT",))
        return ref.reshape(-1, 3).sum(axis=0)

    bare = floor_light()
    for tint, weight in (((0.5, 0.7, 0.9), 1.0), ((0.5, 0.7, 0.9), 0.5), ((1.0, 1.0, 1.0), 1.0)):
        node.inputs["Coat Weight"].default_value = weight
        node.inputs["Coat Tint"].default_value = (*tint, 1.0)
        measured = floor_light() / bare
        model = shaders.coat_tint_emission(node, mat, Warnings())
        print(f"coat tint {tint} weight {weight}: Cycles {np.round(measured, 3)}, "
              f"model {np.round(model, 3)}")
        np.testing.assert_allclose(model, measured, rtol=0.015)


@pytest.mark.usefixtures("fresh_blender_scene")
def test_a_room_lit_by_a_tinted_coated_emitter_matches_cycles():
    """The closed room lit only by a 0.2 m Principled panel (emission 60) under a Coat
    tinted (0.5, 0.7, 0.9), INDIRECT, against Cycles (256 samples): the red channel's
    energy read 2.211 before (the emission untinted; 1/0.453), 1.001 now; within 2 %
    (issue 9's bound; the plain panel reads 1.000)."""
    from support import bake_helpers as bh
    room, block = bh.closed_room(albedo=0.6)
    glow = bh.make_emitter(1.0)
    mat, node = _coated_glow((0.5, 0.7, 0.9), 1.0)
    node.inputs["Emission Strength"].default_value = 60.0
    glow.data.materials[0] = mat
    ratio, rmse, n, _ = bh.room_against_cycles(room, [room, block], 48, "INDIRECT", 256)
    print(f"room lit by a tinted coated panel: energy {ratio:.4f}, RMSE {rmse:.3f}")
    assert n > 400, n
    assert ratio == pytest.approx(1.0, abs=0.02)
