"""The sidebar panel (ui/panel.py) without a window: its classes register under the main
panel (bl_parent_id), every draw() runs on a stub layout that records what it draws, every
setting of Scene.photon_gather appears in exactly one panel, and the last bake's report
(LAST_BAKE_PROPERTY on the scene, written inside the bake's transaction) is shown and
rolled back with a failed bake."""
import itertools
import types

import bpy
import pytest

from photon_gather.engine.errors import BakeError
from photon_gather.operators import images as images_mod
from photon_gather.operators import pipeline
from photon_gather.operators.properties import PhotonGatherSettings
from photon_gather.ui import panel
from support.bake_helpers import configure, run_job, small_scene

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

MAIN = panel.PHOTON_GATHER_PT_bake
SUB_PANELS = (panel.PHOTON_GATHER_PT_atlas, panel.PHOTON_GATHER_PT_gather,
              panel.PHOTON_GATHER_PT_advanced)


def settings_names():
    """Every property of Scene.photon_gather (read once the add-on is registered)."""
    return [p.identifier for p in PhotonGatherSettings.bl_rna.properties
            if p.identifier not in ("rna_type", "name")]


class StubLayout:
    """Stands in for bpy.types.UILayout: every sub-layout shares one record of the
    prop(), label() and operator() calls made through it."""

    def __init__(self, record=None):
        self.record = record if record is not None else {"props": [], "labels": [],
                                                         "operators": []}

    def prop(self, data, name, **kwargs):
        assert hasattr(data, name), name  # a typo'd property would raise in Blender too
        self.record["props"].append(name)

    def label(self, text="", **kwargs):
        self.record["labels"].append(text)

    def operator(self, idname, **kwargs):
        self.record["operators"].append(idname)
        return types.SimpleNamespace()  # takes the operator's properties (preview = True)

    def _child(self, *args, **kwargs):
        return StubLayout(self.record)

    column = row = box = split = column_flow = grid_flow = _child

    def separator(self, **kwargs):
        pass


def draw(cls, context=None):
    """Run ``cls.draw`` on a stub layout (a Panel cannot be instantiated outside
    Blender's UI, so draw runs unbound on a stand-in for the panel)."""
    stand_in = types.SimpleNamespace(layout=StubLayout())
    cls.draw(stand_in, context or bpy.context)
    return stand_in.layout.record


def drawn_by_panel(context=None):
    return {cls.bl_idname: draw(cls, context)["props"] for cls in (MAIN,) + SUB_PANELS}


def test_panels_register_under_the_main_panel():
    assert panel.classes[0] is MAIN and set(panel.classes[1:]) == set(SUB_PANELS)
    for cls in panel.classes:
        assert hasattr(bpy.types, cls.bl_idname), cls.bl_idname  # registered
        assert (cls.bl_space_type, cls.bl_region_type, cls.bl_category) == \
            ("VIEW_3D", "UI", "Photon Gather")
    assert not getattr(MAIN, "bl_parent_id", "")
    for cls in SUB_PANELS:
        assert cls.bl_parent_id == MAIN.bl_idname
        assert cls.bl_options == {"DEFAULT_CLOSED"}
        assert cls.bl_label


# Every combination of the settings that change what is drawn.
STATES = [dict(zip(("bake_until", "auto_kernel", "lighting"), values)) for values in
          itertools.product(("PHOTONS", "NOISE", "TIME"), (True, False), ("INDIRECT", "FULL"))]


@pytest.mark.parametrize("state", STATES, ids=lambda s: "-".join(str(v) for v in s.values()))
def test_every_setting_drawn_is_drawn_once(state):
    configure(**state)
    drawn = drawn_by_panel()
    everything = [name for names in drawn.values() for name in names]
    assert len(everything) == len(set(everything)), drawn
    assert set(everything) <= set(settings_names())


def test_every_setting_has_exactly_one_panel():
    homes = {}
    for state in STATES:
        configure(**state)
        for idname, names in drawn_by_panel().items():
            for name in names:
                homes.setdefault(name, set()).add(idname)
    names = settings_names()
    assert "photons" in names  # read while registered: not an empty list
    assert sorted(homes) == sorted(names), set(names) ^ set(homes)
    # target_noise is the one setting with two purposes: with Bake Until: Target Noise
    # it is on the main panel (what the bake stops at), otherwise in Gather (what the
    # automatic radius aims at); in every state it is in one panel only (test above).
    moving = {name: ids for name, ids in homes.items() if len(ids) > 1}
    assert moving == {"target_noise": {MAIN.bl_idname, panel.PHOTON_GATHER_PT_gather.bl_idname}}


def test_the_layout_at_default_settings():
    drawn = drawn_by_panel()
    assert drawn == {
        "PHOTON_GATHER_PT_bake": ["bake_until", "photons", "resolution", "lighting",
                                   "specular", "directional"],
        "PHOTON_GATHER_PT_atlas": ["atlas", "uv_source", "uv_map"],
        "PHOTON_GATHER_PT_gather": ["auto_kernel", "target_noise", "max_kernel_radius",
                                    "kernel_shape", "normal_threshold", "gather_method",
                                    "denoiser"],
        "PHOTON_GATHER_PT_advanced": ["world_light", "max_bounces", "seed", "processes", "tracer",
                                      "output_dir", "keep_debug_maps"],
    }
    ops = draw(MAIN)["operators"]
    assert ops == ["photon_gather.bake", "photon_gather.bake", "photon_gather.preview",
                   "photon_gather.preview_keep", "photon_gather.unwrap", "photon_gather.clear"]


def test_the_last_bake_is_reported_on_the_panel():
    objects = small_scene()
    assert draw(MAIN)["labels"] == []  # nothing baked yet
    job = run_job()
    summary = bpy.context.scene[pipeline.LAST_BAKE_PROPERTY]
    report = job.report
    assert summary.startswith(f"{report.objects} objects, {report.photons / 1e6:.2f} M photons, ")
    seconds = float(summary.rsplit(", ", 1)[1].removesuffix(" s"))
    assert 0 <= seconds <= report.seconds + 0.05  # measured when the lightmaps are written
    context = types.SimpleNamespace(scene=bpy.context.scene, active_object=objects[0])
    labels = draw(MAIN, context)["labels"]
    image = objects[0].photon_gather.lightmap
    assert labels[:2] == [f"Last bake: {summary}", f"Lightmap: {image.name}"]
    noise = image[images_mod.NOISE_PROPERTY]
    assert labels[2] == f"Noise ~{noise:.1%} (estimated at bake)"


def test_a_failed_bake_keeps_the_previous_report(monkeypatch):
    small_scene()
    configure(atlas="OBJECT")
    scene = bpy.context.scene
    real_save = images_mod.save_lightmap
    calls = [0]

    def failing_save(image, directory):
        calls[0] += 1
        if calls[0] == 2:  # the first image and the report are written: undo both
            raise BakeError("disk full (simulated)")
        return real_save(image, directory)

    monkeypatch.setattr(images_mod, "save_lightmap", failing_save)
    with pytest.raises(BakeError):
        run_job()
    assert pipeline.LAST_BAKE_PROPERTY not in scene  # no bake before: none after
    monkeypatch.setattr(images_mod, "save_lightmap", real_save)
    run_job()
    before = scene[pipeline.LAST_BAKE_PROPERTY]
    calls[0] = 0
    monkeypatch.setattr(images_mod, "save_lightmap", failing_save)
    with pytest.raises(BakeError):
        run_job(photons=10_000)
    assert scene[pipeline.LAST_BAKE_PROPERTY] == before


def test_every_setting_has_a_tooltip():
    """Each property of Scene.photon_gather (and each choice of its enums) says what it
    does when the mouse rests on it: a description, not just a name."""
    for prop in PhotonGatherSettings.bl_rna.properties:
        if prop.identifier in ("rna_type", "name"):
            continue
        assert len(prop.description) > 15, prop.identifier
        for item in getattr(prop, "enum_items", ()):
            assert item.description, (prop.identifier, item.identifier)
