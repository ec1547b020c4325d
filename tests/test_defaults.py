"""The defaults are the product (issue 9): a bake with nothing set picks its kernel per
texel, gathers across UV seams, leaves invalid texels out and follows every path to its
roulette end; a radius a user or a script asks for is a fixed kernel."""
import bpy
import pytest

from photon_gather.engine.settings import BakeSettings
from photon_gather.operators import batch
from photon_gather.operators.properties import to_settings

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")


def test_default_settings_are_the_automatic_surface_gather():
    d = BakeSettings()
    assert d.gather_method == "SURFACE" and d.auto_kernel and d.max_kernel_radius == 16
    assert d.max_bounces >= 128
    # The generated layout's padding does not follow the radius any more.
    assert d.chart_padding == d.with_changes(kernel_radius=9).chart_padding == 4
    props = bpy.context.scene.photon_gather
    s = to_settings(props)
    assert (s.gather_method, s.auto_kernel, s.max_kernel_radius) == ("SURFACE", True, 16)


def test_a_radius_asked_for_is_a_fixed_kernel():
    props = bpy.context.scene.photon_gather
    assert props.auto_kernel
    props.kernel_radius = 5  # the INTERFACE name, set by a script
    assert not props.auto_kernel and to_settings(props).kernel_radius == 5
    props.auto_kernel = True
    assert to_settings(props, kernel_radius=3).auto_kernel is False
    args = batch._parser().parse_args(["bake", "--kernel-radius", "4"])
    assert batch._settings(bpy.context.scene, args).auto_kernel is False
    props.auto_kernel = True
    args = batch._parser().parse_args(["bake", "--kernel-radius", "4", "--auto-kernel"])
    assert batch._settings(bpy.context.scene, args).auto_kernel is True


def test_surface_gather_radius_is_bounded():
    from photon_gather.engine.errors import BakeError
    with pytest.raises(BakeError, match="surface gather takes at most 16"):
        BakeSettings(auto_kernel=False, kernel_radius=20, resolution=256).validated()
    BakeSettings(auto_kernel=False, kernel_radius=20, resolution=256,
                 gather_method="LOOP").validated()


def test_many_charts_fit_with_less_padding_and_say_so():
    """Thousands of charts in a small lightmap: 4 texels of padding around each is more
    than the image. The default (surface) gather crosses chart borders, so the atlas is
    packed with 2 (or 1) texels instead, and the bake says so rather than refusing (a
    31k-triangle hall scene failed at the defaults this way)."""
    import bmesh
    import numpy as np

    from devkit import scenes
    from support.bake_helpers import run_job, select_only
    bm = bmesh.new()
    rng = np.random.default_rng(0)
    for i in range(100):  # 100 separate, randomly turned quads: 100 charts
        c = rng.uniform(-1, 1, 3)
        a, b = rng.normal(size=3), rng.normal(size=3)
        a /= np.linalg.norm(a)
        b -= a * (a @ b)
        b /= np.linalg.norm(b)
        vs = [bm.verts.new(tuple(c + 0.05 * (sa * a + sb * b)))
              for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        bm.faces.new(vs)
    mesh = bpy.data.meshes.new("Shards")
    bm.to_mesh(mesh)
    ob = bpy.data.objects.new("Shards", mesh)
    bpy.context.scene.collection.objects.link(ob)
    ob.data.materials.append(scenes.make_material("Grey", 0.5))
    scenes.add_light("POINT", power=100.0)
    select_only([ob])
    job = run_job(photons=20_000, resolution=64)
    said = [w for w in job.report.warnings if "texels between them (not 4)" in w]
    assert len(said) == 1, job.report.warnings
    assert ob.photon_gather.lightmap is not None
    # An explicit padding is the user's: no quiet fallback, the refusal names the fix.
    from photon_gather.engine.errors import BakeError
    with pytest.raises(BakeError, match="raise 'resolution'"):
        run_job(photons=20_000, resolution=64, padding=4)
