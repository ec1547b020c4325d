"""The defaults are the product (issue 9): a bake with nothing set picks its kernel per
texel, gathers across UV seams, leaves invalid texels out and follows every path to its
roulette end; a radius a user or a script asks for is a fixed kernel."""
import bpy
import pytest

from photon_gather.gpu_passes.settings import BakeSettings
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
    from photon_gather.gpu_passes.errors import BakeError
    with pytest.raises(BakeError, match="surface gather takes at most 16"):
        BakeSettings(auto_kernel=False, kernel_radius=20, resolution=256).validated()
    BakeSettings(auto_kernel=False, kernel_radius=20, resolution=256,
                 gather_method="LOOP").validated()
