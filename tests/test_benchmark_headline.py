"""The headline benchmark's texel bookkeeping on a real scene (bpy, no GL, no bake):
the Cornell box in Blender's Lightmap Pack layout, rasterised at the texel centres
(benchmarks/headline.py ``Texels``), and the floor split around the two boxes resting on
it (``floor_masks``), checked against the geometry the builder made."""
import importlib.util
import math
import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return sys.modules[name]


def test_cornell_lightmap_pack_texels_and_floor_footprints():
    scenes = _load("scenes")
    headline = _load("headline")
    metrics = _load("metrics")
    res = 168
    bench = scenes.cornell()
    uv_map = scenes.lightmap_pack_layout(bench)
    texels = headline.Texels(bench.objects, uv_map, res)
    # Every object owns texels; each texel's world position lies on its object: the
    # floor's at z = 0 inside the 1 x 1 m floor.
    assert set(np.unique(texels.labels)) == set(range(-1, 7))
    fi = texels.names.index("Floor")
    floor = texels.labels == fi
    np.testing.assert_allclose(texels.world[floor][:, 2], 0.0, atol=1e-9)
    assert (np.abs(texels.world[floor][:, :2]) <= 0.5 + 1e-9).all()
    # One texel's world area times the floor's texels is the floor's area (1 m^2), to
    # the rounding of a chart's area to whole texel centres (~ perimeter / side, 3 %).
    assert (texels.texel_size[floor] ** 2).sum() == pytest.approx(1.0, rel=0.03)

    covered = texels.labels >= 0
    compared = metrics.interior_texels(covered)
    masks = headline.floor_masks(bench, texels, compared)
    # Two 0.3 x 0.3 m footprints: 0.18 m^2 under the boxes, to a texel row around them.
    size = float(np.median(texels.texel_size[floor]))
    under_area = masks["under"].sum() * size ** 2
    assert under_area == pytest.approx(0.18, abs=2 * 4 * 0.3 * size)
    assert "ShortBox 0.090 m2" in masks["footprints"] and "TallBox 0.090 m2" in masks["footprints"]
    # The band: about perimeter x 1.5 texels (2 x 1.2 m), and no texel of it or outside it
    # is under a box; the other surfaces are all compared non-floor texels.
    band_area = masks["near"].sum() * size ** 2
    assert band_area == pytest.approx(2 * 1.2 * 1.5 * size, rel=0.25)
    assert not (masks["under"] & (masks["near"] | masks["outside"])).any()
    assert (masks["others"] == (compared & covered & (texels.labels != fi))).all()
    pts = texels.world[masks["outside"]][:, :2]
    for name in ("ShortBox", "TallBox"):
        v = headline.world_vertices(next(ob for ob in bench.objects if ob.name == name))
        hull = metrics.convex_hull_2d(v[np.abs(v[:, 2]) < 1e-6][:, :2])
        d = metrics.convex_polygon_distance(pts, hull)
        assert d.min() >= 1.5 * size * 0.999
    assert math.isfinite(size)
