"""The live preview (issue 12): the progressive loop headless, its radius schedule, Keep,
the edit classifier and restarts, the clean-up. Judged on the closed sphere of
docs/physics.md (exactly uniform E_ind / pi = Phi rho / ((1 - rho) A pi)) and against a
bake of the same photon rounds."""
import dataclasses
import math
import os
import time
import multiprocessing

import bpy
import numpy as np
import pytest

import photon_gather
from photon_gather.engine import bake_gather, preview_loop
from photon_gather.operators import images as images_mod
from photon_gather.operators import material as material_mod
from photon_gather.operators import pipeline, preview
from photon_gather.operators.properties import to_settings
from devkit import scenes
from support import bake_helpers

pytestmark = pytest.mark.usefixtures("fresh_blender_scene")

RHO, POWER = 0.5, 100.0


def _children():
    """PIDs whose parent is this process (any kind: workers, servers, trackers)."""
    me, out = os.getpid(), []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me and fields[0] != "Z":
            out.append(int(entry))
    return out


def _shm_blocks():
    """This process's shared-memory blocks (named after its pid)."""
    mine = f"photon_gather_preview_{os.getpid()}_"
    return [n for n in os.listdir("/dev/shm") if n.startswith(mine)] \
        if os.path.isdir("/dev/shm") else []


@pytest.fixture
def sphere():
    ob, _, mesh_area = scenes.closed_sphere(radius=1.0, albedo=RHO, subdivisions=3,
                                            power=POWER)
    bake_helpers.select_only([ob])
    bake_helpers.configure(resolution=64, max_bounces=24)
    return ob, POWER / mesh_area * RHO / (1 - RHO) / math.pi


def _level(ctl, ob):
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    maps = ctl.job.groups[0].maps
    covered = maps.surface_id > 0
    level = (rgb[covered, 0] * maps.area[covered]).sum() / maps.area[covered].sum()
    return rgb, covered, level


def _controller(objects, rounds, processes=1, use_server=False):
    settings = to_settings(bpy.context.scene.photon_gather)
    return preview.Controller(bpy.context, settings, objects, use_server=use_server,
                              limit=rounds, processes=processes)


def _run(ctl):
    """Tick until the round limit is traced, then finish (the last picture holds every
    round)."""
    while not ctl.workers.done():
        ctl.tick()
    ctl.finish()
    return ctl


# ----------------------------------------------------------------------------- schedule

def test_schedule_is_knaus_zwicker():
    a = preview_loop.ALPHA
    assert preview_loop.kz_ratio(1) == pytest.approx(1.0, rel=1e-12)
    for i in (1, 2, 5, 40):
        # r^2_{i+1} = r^2_i (i + alpha) / (i + 1): the recurrence, exactly.
        assert preview_loop.kz_ratio(i + 1) / preview_loop.kz_ratio(i) == \
            pytest.approx((i + a) / (i + 1), rel=1e-12)
    # The target gives a radius^2 ~ k(i) at N = i * unit photons: 1 / (N target^2) ~ k(i).
    unit = preview_loop.SCHEDULE_UNIT
    for i in (2, 10, 100):
        t = preview_loop.noise_target(i * unit)
        assert 1.0 / (i * t ** 2) / (1.0 / preview_loop.START_NOISE ** 2) == \
            pytest.approx(preview_loop.kz_ratio(i), rel=1e-12)
    # It keeps falling, as i^(-1/3) for large i (alpha - 1 = -1/3 in r^2, -1/2 from N).
    t1, t2 = preview_loop.noise_target(1000 * unit), preview_loop.noise_target(8000 * unit)
    assert t2 / t1 == pytest.approx(8 ** (-1 / 3), rel=0.01)
    assert preview_loop.noise_target(0) == preview_loop.START_NOISE


class _Clock:
    """preview_loop's clock, moved by the test only (the rest of ``time`` as it is)."""

    def __init__(self):
        self.t = 1000.0

    def perf_counter(self):
        return self.t

    def sleep(self, seconds):
        self.t += seconds

    def __getattr__(self, name):
        return getattr(time, name)


def test_refresh_schedule_follows_the_rule_and_an_edit_resets_it(sphere, monkeypatch):
    """Fast from the first picture after the start (a kernel refresh every
    REFRESH_SECONDS for FAST_SECONDS), then each refresh SPACING_GROWTH x the time since
    that picture later (at most MAX_SPACING) and denoised; an edit starts the schedule
    again. One unforked process (a small round traced per step: every refresh has new
    photons) on a clock that only the test moves, in steps of ``dt``: each gap is the
    rule's, rounded up to a step."""
    ob, _ = sphere
    clock = _Clock()
    monkeypatch.setattr(preview_loop, "time", clock)
    monkeypatch.setattr(preview_loop, "ROUND_PHOTONS", 1 << 12)  # quick steps (real time)
    ctl = _controller([ob], 0)
    dt = 0.05
    session, frames = ctl.session, []  # (clock, seconds on the schedule's clock, denoised)
    try:
        def run(until):
            while clock.t < until:
                clock.t += dt
                frame = session.step()
                if frame is not None:
                    frames.append((clock.t, clock.t - session.edit_time, frame.denoised))

        run(session.started + 30.0)
        edit_at, edited = len(frames), clock.t
        session.edited()
        run(clock.t + 5.0)
    finally:
        ctl.close()
    before, after = frames[:edit_at], frames[edit_at:]
    assert before[0][1] == 0.0  # the schedule counts from the first picture
    for (t0, s0, denoised), (t1, _, _) in zip(before, before[1:]):
        # Measured from the step the refresh ran at: the rule's period, up to one step.
        period = preview_loop.refresh_period(None, s0)
        assert period <= t1 - t0 <= period + dt + 1e-9, (s0, t1 - t0)
        assert denoised == (not preview_loop.fast(s0))
    fast = [f for f in before if preview_loop.fast(f[1])]
    assert len(fast) >= preview_loop.FAST_SECONDS / preview_loop.REFRESH_SECONDS
    # The spacing grew (at 25 s and more: MAX_SPACING) ...
    assert before[-1][0] - before[-2][0] >= preview_loop.MAX_SPACING
    # ... and the edit reset it: the last refresh was more than REFRESH_SECONDS before
    # the edit, so the next comes at the first step after it, then fast and kernel-only
    # again for FAST_SECONDS.
    assert edited - before[-1][0] > preview_loop.REFRESH_SECONDS
    assert after[0][0] - edited <= dt + 1e-9
    assert after[0][1] == 0.0 and not any(f[2] for f in after if preview_loop.fast(f[1]))
    gaps = np.diff([f[0] for f in after if preview_loop.fast(f[1])])
    assert len(gaps) >= 4 and np.all(np.abs(gaps - preview_loop.REFRESH_SECONDS) <= dt + 1e-9)
    assert multiprocessing.active_children() == [] and _children() == []


def test_no_refresh_starts_while_the_eye_moves(sphere):
    """While the picture is a quick view gather (the eye moving, Specular View) no
    refresh starts, however long (it would hold up the next eye's picture); the first
    step after the eye stopped (a full view picture) refreshes with every photon traced
    meanwhile. One unforked process: each step traces a round."""
    ob, _ = sphere
    ctl = _controller([ob], 0)
    session = ctl.session
    try:
        while session.step() is None:
            pass
        session.frame = dataclasses.replace(session.frame, quick=time.perf_counter())
        photons, t = session.frame.photons, time.perf_counter()
        while time.perf_counter() - t < 4 * preview_loop.REFRESH_SECONDS:
            assert session.step() is None
        traced = session.workers.totals().photons
        assert traced > photons
        session.frame = dataclasses.replace(session.frame, quick=0.0)
        frame = session.step()
        assert frame is not None and frame.photons >= traced
    finally:
        ctl.close()


# ----------------------------------------------------------------------------- headless operator

def test_preview_operator_level_wiring_and_cleanup(sphere, tmp_path):
    ob, exact = sphere
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    bake_helpers.select_only([ob])
    before = bake_helpers.file_state()["materials"]
    assert bpy.ops.photon_gather.preview(duration=2.0) == {"FINISHED"}
    ctl = preview._LAST
    image = ob.photon_gather.lightmap
    assert image is not None and ctl.frame_stats["photons"] >= preview_loop.round_photons(0)
    # Level: the exact E_ind / pi within 2 % (the area-weighted mean of ~2,000 texels of
    # a few % noise each is good to well under 1 %; the bake's own sphere test allows 2 %).
    _, covered, level = _level(ctl, ob)
    assert level == pytest.approx(exact, rel=0.02)
    # Wired into the material like a bake, in memory only: nothing on disk.
    assert material_mod._our_nodes(ob.material_slots[0].material.node_tree)
    assert not (tmp_path / "photon_gather").exists()
    assert image.packed_file is None and image.filepath_raw == ""
    assert sorted(os.listdir(tmp_path)) == ["scene.blend"]
    # Stopped: no process left behind, no shared memory.
    assert multiprocessing.active_children() == [] and _children() == []
    assert _shm_blocks() == []
    # clear() undoes the wiring exactly.
    assert bpy.ops.photon_gather.clear() == {"FINISHED"}
    assert bake_helpers.file_state()["materials"] == before


def test_zero_duration_headless_is_refused(sphere):
    with pytest.raises(RuntimeError, match="duration > 0"):
        bpy.ops.photon_gather.preview(duration=0.0)
    assert sphere[0].photon_gather.lightmap is None


# ----------------------------------------------------------------------------- convergence

def test_error_falls_with_photons(sphere):
    """The exact error against the analytic level and the noise estimate both fall from
    2 to 8 rounds (7x the photons with FIRST_ROUNDS = 6: noise ~ (N r^2)^-1/2 with the
    schedule's r^2 ~ k(i) gives about 7^-1/3 = 0.52 where the radius is above its floor
    of 1, 7^-1/2 = 0.38 at it)."""
    ob, exact = sphere
    # The schedule's unit is the bake's photon count: 2 rounds, so 2 -> 8 rounds is
    # i = 1 -> 4 of the schedule (below the unit the preview gathers as the bake does,
    # at a fixed noise target).
    bake_helpers.configure(photons=sum(preview_loop.round_photons(r) for r in range(2)))
    errors, noises = [], []
    for rounds in (2, 8):
        ctl = _run(_controller([ob], rounds))
        assert ctl.totals.rounds == rounds
        rgb, covered, _ = _level(ctl, ob)
        valid = covered & (ctl.job.groups[0].maps.coverage >= 0.999)
        errors.append(float(np.sqrt(np.mean((rgb[valid, 0] / exact - 1) ** 2))))
        noises.append(ctl.frame_stats["noise"])
    assert errors[1] < 0.8 * errors[0], errors
    assert noises[1] < 0.8 * noises[0], noises
    # The estimate is the noise of the same lightmap: on the sphere (no blur) it agrees
    # with the exact error within 25 % (the estimate's own scatter at these counts).
    for e, n in zip(errors, noises):
        assert n == pytest.approx(e, rel=0.25)


def _bake_rounds(objects, rounds):
    """A bake through BakeJob's stages that traces the preview's rounds 0..rounds-1
    (round_photons(r) each, combined as a progressive bake combines them), gathered."""
    job = pipeline.BakeJob(bpy.context, to_settings(bpy.context.scene.photon_gather),
                           objects=objects)
    engine = job.engine
    job._read_scene()
    job._build_uvs()
    job._texel_maps()
    engine.tscene = engine.trace_scene()
    engine.find_invalid_texels()
    sizes = [preview_loop.round_photons(r) for r in range(rounds)]
    for r, n in enumerate(sizes):
        for _ in engine.trace_round(n, r, sum(sizes[:r]), sum(sizes)):
            pass
    bake_gather.gather(engine)
    return job


def test_keep_equals_a_bake_of_the_same_rounds(sphere):
    """Keep gathers the preview's photons with the bake's settings: the same lightmap as a
    bake that traced the same rounds (round r = trace(round_index=r), combined
    photon-weighted), to float32 rounding of the photon map (sums in another order)."""
    ob, _ = sphere
    ctl = _run(_controller([ob], 3, processes=2))
    assert ctl.totals.rounds == 3
    preview._LAST = ctl
    assert bpy.ops.photon_gather.preview_keep() == {"FINISHED"}
    kept = images_mod.read_pixels(ob.photon_gather.lightmap)[..., :3].astype(np.float64)
    # The reference: BakeJob's stages, the same three rounds (round_photons(r) each).
    job = _bake_rounds([ob], 3)
    reference = job.groups[0].rgba[..., :3].astype(np.float64)
    assert job.report.photons == ctl.totals.photons
    scale = reference.max()
    assert np.abs(kept - reference).max() <= 1e-5 * scale
    assert ob.photon_gather.lightmap.get(images_mod.NOISE_PROPERTY) == \
        pytest.approx(job.report.noise, rel=1e-4)


# ----------------------------------------------------------------------------- edits

def test_classifier_on_fingerprints():
    base = {"lights": {1: ("a",)}, "materials": {7: ("m",)},
            "meshes": {2: {"topology": (8, 6, 24, ()), "geometry": ("g",), "materials": (7,)}}}
    import copy
    assert preview.classify_changes(base, copy.deepcopy(base)) is None
    moved = copy.deepcopy(base)
    moved["lights"][1] = ("b",)
    assert preview.classify_changes(base, moved) == preview.LIGHTS
    recoloured = copy.deepcopy(base)
    recoloured["materials"][7] = ("n",)
    assert preview.classify_changes(base, recoloured) == preview.MATERIALS
    shifted = copy.deepcopy(base)
    shifted["meshes"][2]["geometry"] = ("h",)
    assert preview.classify_changes(base, shifted) == preview.GEOMETRY
    added = copy.deepcopy(base)
    added["meshes"][3] = base["meshes"][2]
    assert preview.classify_changes(base, added) == preview.TOPOLOGY
    both = copy.deepcopy(moved)
    both["meshes"][2]["geometry"] = ("h",)
    assert preview.classify_changes(base, both) == preview.GEOMETRY  # the heavier one


def test_fingerprint_sees_what_the_photons_see():
    objects = bake_helpers.closed_room()
    lamp = bake_helpers.make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    bake_helpers.select_only(objects)
    vl = bpy.context.view_layer

    def after(edit):
        old = preview.fingerprint(vl)
        edit()
        vl.update()
        return preview.classify_changes(old, preview.fingerprint(vl))

    # Unrelated: rename, select, move the camera.
    assert after(lambda: setattr(objects[0], "name", "RoomRenamed")) is None
    assert after(lambda: objects[1].select_set(False)) is None
    assert after(lambda: setattr(cam, "location", (3.0, 1.0, 2.0))) is None
    assert after(lambda: setattr(lamp.data, "name", "LampData")) is None
    # Lights: moved, power, colour, deleted.
    assert after(lambda: setattr(lamp, "location", (0.3, 0.2, 1.4))) == preview.LIGHTS
    assert after(lambda: setattr(lamp.data, "energy", 50.0)) == preview.LIGHTS
    assert after(lambda: setattr(lamp.data, "color", (1.0, 0.5, 0.5))) == preview.LIGHTS
    # Material colour, object moved, object added.
    mat = objects[1].material_slots[0].material
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    assert after(lambda: bsdf.inputs["Base Color"].__setattr__(
        "default_value", (0.2, 0.8, 0.2, 1.0))) == preview.MATERIALS
    assert after(lambda: setattr(objects[1], "location", (0.0, 0.0, 0.1))) == preview.GEOMETRY
    # Vertex colours (an albedo graph reads them): added, then painted.
    paint = objects[1].data.color_attributes
    assert after(lambda: paint.new("Paint", "FLOAT_COLOR", "POINT")) == preview.MATERIALS
    assert after(lambda: paint["Paint"].data[0].__setattr__(
        "color", (0.1, 0.2, 0.3, 1.0))) == preview.MATERIALS
    # A collection instance: moved, its collection's mesh edited, an object added to it.
    source = bpy.data.collections.new("Props")
    prop = bpy.data.objects.new("Prop", objects[1].data.copy())
    source.objects.link(prop)
    holder = bpy.data.objects.new("Holder", None)
    holder.instance_type, holder.instance_collection = "COLLECTION", source
    bpy.context.scene.collection.objects.link(holder)
    vl.update()
    assert after(lambda: setattr(holder, "location", (0.2, 0.0, 0.0))) == preview.GEOMETRY
    assert after(lambda: prop.data.vertices[0].co.__setattr__("z", 0.9)) == preview.GEOMETRY
    assert after(lambda: source.objects.link(
        bpy.data.objects.new("Prop2", objects[1].data.copy()))) == preview.TOPOLOGY
    # Ray visibility (both off leaves an object out of the tracer).
    assert after(lambda: setattr(objects[1], "visible_shadow", False)) == preview.TOPOLOGY
    # A light's node tree (its Emission strength multiplies the power).
    lamp.data.use_nodes = True
    assert after(lambda: lamp.data.node_tree.nodes["Emission"].inputs["Strength"].__setattr__(
        "default_value", 2.0)) == preview.LIGHTS
    assert after(lambda: scenes.add_light("POINT", location=(0, 0, 1.0))) == preview.LIGHTS
    assert after(lambda: bpy.data.objects.remove(lamp)) == preview.LIGHTS
    extra = bake_helpers.closed_room  # a new mesh: topology
    assert after(lambda: extra()) == preview.TOPOLOGY


def test_moved_light_restarts_and_changes_the_result_unrelated_edit_does_not():
    objects = bake_helpers.closed_room()
    lamp = bake_helpers.make_light("POINT", location=(-0.6, 0.0, 1.0), power=100.0)
    bake_helpers.configure(resolution=32, max_bounces=24)
    bake_helpers.select_only(objects)
    ctl = _controller(objects, 0)
    try:
        while ctl.workers.slots[0].header[1] < 2:
            ctl.tick()
        ctl.tick()
        uvs = [g.uvs for g in ctl.job.groups]
        # Unrelated edits: nothing restarts (the handler marks dirty, the check finds
        # nothing the photons see).
        objects[0].name = "Renamed"
        objects[1].select_set(False)
        bpy.context.view_layer.update()
        ctl.mark_dirty()
        assert ctl.check_edits(bpy.context, force=True) is None and ctl.restarts == 0
        # The handler itself marks the controller dirty on a depsgraph update.
        ctl.dirty_since = None
        preview._ACTIVE = ctl
        try:
            lamp.location = (0.6, 0.0, 1.0)
            bpy.context.view_layer.update()  # depsgraph_update_post -> _on_depsgraph
            preview._on_depsgraph(bpy.context.scene, bpy.context.evaluated_depsgraph_get())
        finally:
            preview._ACTIVE = None
        assert ctl.dirty_since is not None
        before = _left_right(ctl)
        assert ctl.check_edits(bpy.context, force=True) == preview.LIGHTS
        assert ctl.restarts == 1
        assert all(a is b for a, b in zip([g.uvs for g in ctl.job.groups], uvs))  # atlas kept
        while ctl.workers.slots[0].header[1] < 2:
            ctl.tick()
    finally:
        ctl.finish()
    after = _left_right(ctl)
    # The light moved from the -x side to the +x side: the brighter side wall changes
    # sides (measured: left / right 1.31 before, 0.83 after; each mean over ~150 texels
    # of a few % noise is good to ~1 %, so 1.15 is far outside the noise).
    assert before[0] > 1.15 * before[1] and after[1] > 1.15 * after[0], (before, after)
    assert _children() == []


def _left_right(ctl):
    """Mean lightmap of the room's texels at x < -0.9 and x > 0.9 (the two side walls)."""
    group = ctl.job.groups[0]
    ob = group.records[0].ob
    rgb = images_mod.read_pixels(ob.photon_gather.lightmap)[..., 0]
    pos, sid = group.maps.position, group.maps.surface_id
    left = (sid > 0) & (pos[..., 0] < -0.9)
    right = (sid > 0) & (pos[..., 0] > 0.9)
    return float(rgb[left].mean()), float(rgb[right].mean())


# ----------------------------------------------------------------------------- clean-up

def test_gather_server_path_and_stops_leave_nothing(sphere):
    """The UI path (forked tracing workers, the gather in a spawned server, frames through
    shared memory): pictures arrive, and stopping through load_pre or unregister leaves no
    process and no shared memory behind."""
    ob, exact = sphere
    import time
    for stop in ("load_pre", "unregister"):
        ctl = _controller([ob], 0, processes=1, use_server=True)
        preview._ACTIVE = ctl
        deadline = time.perf_counter() + 60
        while ctl.frames_applied == 0 and time.perf_counter() < deadline:
            ctl.tick()
            time.sleep(0.02)
        assert ctl.frames_applied >= 1
        assert _children() != []
        if stop == "load_pre":
            # A restart through the server: frames gathered before it are dropped, the
            # next one comes from the new session.
            lamp = next(o for o in bpy.data.objects if o.type == "LIGHT")
            lamp.location.z += 0.3
            bpy.context.view_layer.update()
            ctl.mark_dirty()
            assert ctl.check_edits(bpy.context, force=True) == preview.LIGHTS
            applied = ctl.frames_applied
            deadline = time.perf_counter() + 60
            while ctl.frames_applied == applied and time.perf_counter() < deadline:
                ctl.tick()
                time.sleep(0.02)
            assert ctl.frames_applied > applied
            assert ctl.frame_stats["session"] == ctl.session_id == 2
            # A power edit through the server: the same photons, rescaled (a new session
            # of the gather, no restart of the tracing), the picture twice as bright.
            level, photons = _level(ctl, ob)[2], ctl.frame_stats["photons"]
            lamp.data.energy *= 2.0
            bpy.context.view_layer.update()
            ctl.mark_dirty()
            assert ctl.check_edits(bpy.context, force=True) == preview.LIGHTS
            assert ctl.restarts == 1 and ctl.rescales == 1 and ctl.session_id == 3
            deadline = time.perf_counter() + 60
            while ctl.frame_stats["session"] != 3 and time.perf_counter() < deadline:
                ctl.tick()
                time.sleep(0.02)
            assert ctl.frame_stats["photons"] >= photons
            # Twice the level within 6 % (two pictures of a few % noise each, 3 % below).
            assert _level(ctl, ob)[2] == pytest.approx(2.0 * level, rel=0.06)
            lamp.data.energy /= 2.0  # the next controller checks the exact level
            preview._on_load_pre()
        else:
            photon_gather.unregister()
            photon_gather.register()
        assert preview._ACTIVE is None
        assert _children() == [] and _shm_blocks() == []
    _, _, level = _level(ctl, ob)
    assert level == pytest.approx(exact, rel=0.03)  # fewer photons here: 3 %


def test_restarts_reuse_the_atlas_until_the_topology_changes():
    """Each kind of edit restarts with what stays valid: a material keeps atlas and texel
    maps, a moved object keeps the atlas (new texel maps), a new mesh rebuilds both."""
    objects = bake_helpers.closed_room()
    bake_helpers.make_light("POINT", location=(-0.3, -0.2, 1.4), power=100.0)
    bake_helpers.configure(resolution=32, max_bounces=24)
    bake_helpers.select_only(objects)
    ctl = _controller(objects, 0)
    try:
        def step_and(edit, expected):
            while ctl.workers.slots[0].header[1] < 1:
                ctl.tick()
            ctl.session.step(force=True)
            uvs, maps = ctl.job.groups[0].uvs, ctl.job.groups[0].maps
            edit()
            bpy.context.view_layer.update()
            ctl.mark_dirty()
            assert ctl.check_edits(bpy.context, force=True) == expected
            return uvs, maps

        mat = objects[1].material_slots[0].material
        bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
        uvs, maps = step_and(lambda: bsdf.inputs["Base Color"].__setattr__(
            "default_value", (0.9, 0.2, 0.2, 1.0)), preview.MATERIALS)
        assert ctl.job.groups[0].uvs is uvs and ctl.job.groups[0].maps is maps
        # The new albedo is what the tracer sees now.
        block = [r for r in ctl.job.records if r.ob == objects[1]][0]
        assert ctl.job.materials[block.material[0]].albedo[1] < 0.3
        uvs, maps = step_and(lambda: setattr(objects[1], "location", (0.0, 0.0, 0.05)),
                             preview.GEOMETRY)
        assert ctl.job.groups[0].uvs is uvs and ctl.job.groups[0].maps is not maps
        uvs, maps = step_and(lambda: scenes.add_light("POINT", location=(0.2, 0.2, 1.0)),
                             preview.LIGHTS)
        assert ctl.job.groups[0].uvs is uvs and ctl.job.groups[0].maps is maps
        assert len(ctl.job.lights) == 2
        import bmesh
        bm = bmesh.new()
        bmesh.ops.create_cube(bm, size=0.2)
        bmesh.ops.translate(bm, vec=(-0.5, -0.5, 0.1), verts=bm.verts)
        uvs, maps = step_and(lambda: scenes._object_from_bmesh("Cube2", bm, mat),
                             preview.TOPOLOGY)
        assert ctl.job.groups[0].uvs is not uvs
        assert ctl.restarts == 4
        # Undo / redo reload every data-block: a full re-read, whatever changed.
        preview._ACTIVE = ctl
        try:
            preview._on_undo()
        finally:
            preview._ACTIVE = None
        assert ctl.check_edits(bpy.context, force=True) == preview.TOPOLOGY
        assert ctl.restarts == 5
        while ctl.workers.slots[0].header[1] < 1:
            ctl.tick()
    finally:
        ctl.finish()
    assert ctl.frames_applied >= 1 and _children() == []


def test_a_bake_stops_the_preview(sphere):
    ob, exact = sphere
    bake_helpers.configure(photons=50_000)
    ctl = _controller([ob], 0, processes=2)
    preview._ACTIVE = ctl
    while ctl.frames_applied == 0:
        ctl.tick()
    assert _children() != []
    assert bpy.ops.photon_gather.bake() == {"FINISHED"}
    assert preview._ACTIVE is None and _children() == [] and _shm_blocks() == []
    assert ob.photon_gather.lightmap is not None


# ----------------------------------------------------------------------------- selective re-tracing

def _two_lamps():
    objects = bake_helpers.closed_room()
    left = bake_helpers.make_light("POINT", location=(-0.6, 0.0, 1.0), power=100.0)
    right = bake_helpers.make_light("POINT", location=(0.6, 0.0, 1.0), power=100.0)
    bake_helpers.configure(resolution=32, max_bounces=24)
    bake_helpers.select_only(objects)
    return objects, left, right


def _group_photons(ctl):
    return {g.key: g.photons() for g in ctl.workers.groups}


def _tick_until(ctl, rounds):
    while ctl.workers.rounds_done() < rounds:
        ctl.tick()


def _light_edit(ctl, edit):
    """Make ``edit``, and let the preview see it (as the depsgraph handler would)."""
    edit()
    bpy.context.view_layer.update()
    ctl.mark_dirty()
    assert ctl.check_edits(bpy.context, force=True) == preview.LIGHTS


def _like_a_fresh_preview(ctl, objects, rounds, ratio):
    """The finished preview's side walls are a fresh preview's of the scene as it is
    now (``rounds`` rounds) within noise, the left one above ``ratio`` x the right."""
    edited = _left_right(ctl)
    fresh = _left_right(_run(_controller(objects, rounds)))
    # Each wall mean averages ~150 texels of a few % noise (~1 %; the two previews draw
    # other photons for the edited lamp), so the two agree within 4 %.
    assert edited[0] > ratio * edited[1], edited
    assert edited[0] == pytest.approx(fresh[0], rel=0.04)
    assert edited[1] == pytest.approx(fresh[1], rel=0.04)
    assert _children() == []


def test_light_power_edit_rescales_without_retracing():
    """A light's power (and colour) edit rescales its own photons (paths do not depend on
    the power): no restart, every group keeps its photons and goes on accumulating, and
    the picture is a fresh preview's at the new power within noise."""
    objects, left, right = _two_lamps()
    ctl = _controller(objects, 0)
    try:
        _tick_until(ctl, 4)
        assert len(ctl.workers.groups) == 2
        groups = list(ctl.workers.groups)
        before = _group_photons(ctl)
        _light_edit(ctl, lambda: (setattr(left.data, "energy", 300.0),
                                  setattr(left.data, "color", (1.0, 0.8, 0.8))))
        assert ctl.restarts == 0 and ctl.rescales == 1
        assert all(a is b for a, b in zip(ctl.workers.groups, groups))  # the same photons
        assert ctl.workers.groups[0].scale == pytest.approx([3.0, 2.4, 2.4])
        _tick_until(ctl, 10)
        after = _group_photons(ctl)
        assert all(after[k] > before[k] for k in before), (before, after)  # both go on
    finally:
        ctl.finish()
    # The left lamp is now 3x the right one: its wall is the brighter, by (3 x 1.31 + 1)
    # / (3 + 1.31) = 1.14 from one lamp's 1.31 (the test above; 1.0 with the equal lamps
    # before the edit, where a lost rescale would leave it).
    _like_a_fresh_preview(ctl, objects, 10, ratio=1.08)


def test_moving_one_light_retraces_only_that_light():
    """Moving one light re-traces its photons only: the other light's group keeps its
    photons (and its round counter) and the result is a fresh preview's of the moved
    scene within noise."""
    objects, left, right = _two_lamps()
    ctl = _controller(objects, 0)
    try:
        _tick_until(ctl, 6)
        kept, moved = ctl.workers.groups
        kept_photons = kept.photons()
        # To the left side, lower.
        _light_edit(ctl, lambda: setattr(right, "location", (-0.6, 0.0, 0.6)))
        assert ctl.restarts == 1 and ctl.retraced == 1
        groups = ctl.workers.groups
        assert groups[0] is kept and groups[1] is not moved
        assert groups[0].photons() == kept_photons  # kept, not traced again
        assert groups[1].photons() == 0 and moved.slots == []  # the old photons freed
        _tick_until(ctl, 12)
        assert groups[0].photons() >= kept_photons and groups[1].photons() > 0
    finally:
        ctl.finish()
    # Both lamps on the left now: the left wall the brighter, near one lamp's 1.31 (the
    # test above; 1.0 before the move), from the kept lamp's photons and the moved one's
    # new ones together.
    _like_a_fresh_preview(ctl, objects, 12, ratio=1.2)


# ----------------------------------------------------------------------------- the coarse refresh

def _two_islands(h=20, w=24):
    sid = np.zeros((h, w), np.int32)
    sid[1:9, 1:23] = 1   # odd offsets: blocks of island 1 share texels with empty ones
    sid[9:19, 2:22] = 2  # row 9 starts island 2 inside blocks that island 1 owns
    area = np.where(sid > 0, 1e-4, 0.0)
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1.0
    yy, xx = np.mgrid[0:h, 0:w]
    position = np.stack([xx * 0.01, yy * 0.01, np.zeros((h, w))], axis=-1)
    return preview_loop.GroupInputs(area=area, surface_id=sid, normal=normal,
                                    position=position, coverage=(sid > 0) * 1.0)


def test_coarse_blocks_keep_the_photons_and_read_back_a_linear_field_exactly():
    """The half-resolution refresh: each block sums the photons of its island's texels
    (nothing else, none twice), and reading the blocks back bilinearly reproduces a
    field linear in the texel position wherever a texel's four nearest blocks are of
    its island (float32 storage: 1e-6 relative)."""
    g = _two_islands()
    c = preview_loop.coarsen(g)
    rng = np.random.default_rng(3)
    flux = rng.random(g.surface_id.shape + (3,)) * (g.surface_id > 0)[..., None]
    f, fa, fsq = preview_loop.coarse_maps(c, flux, 0.5 * flux, flux[..., 0])
    member = c.member & (g.surface_id > 0)
    for island in (1, 2):
        mine = c.group.surface_id == island
        assert f[mine].sum() == pytest.approx(flux[member & (g.surface_id == island)].sum(),
                                              rel=1e-12)
    assert f.sum() == pytest.approx(flux[member].sum(), rel=1e-12)
    assert c.group.area.sum() == pytest.approx(g.area[member].sum(), rel=1e-12)
    # A linear field at the blocks' centres (texel units of the fine image).
    h2, w2 = c.group.surface_id.shape
    cy, cx = np.mgrid[0:h2, 0:w2]
    field = lambda y, x: 1.0 + 0.05 * y + 0.02 * x  # noqa: E731
    values = field(2 * cy + 0.5, 2 * cx + 0.5).astype(np.float32)
    out = preview_loop.upsample(c, values, smooth=True)
    yy, xx = np.mgrid[0:g.surface_id.shape[0], 0:g.surface_id.shape[1]]
    inside = (c.weights > 0).sum(axis=0) == 4  # all four blocks of the texel's island
    assert inside.sum() > 100
    assert np.allclose(out[inside], field(yy, xx)[inside], rtol=1e-6)
    # Every covered texel reads a value of its own island (none lost on this layout).
    assert not c.lost.any() and np.all(out[g.surface_id > 0] > 0)


def test_gather_level_follows_the_photons():
    """Few photons per texel: the refresh gathers coarse; plenty: at full resolution.
    With m photons' worth per texel the kernel the target needs is
    sqrt(4 / (3 pi m target^2)) texels: 1 photon at 3 % -> 21.7 (two halvings), 1,000
    -> 0.7 (none)."""
    covered = np.ones((8, 8), bool)
    for m, level in ((1.0, 2), (1000.0, 0)):
        flux = np.full((8, 8, 3), m)  # luminance m per texel, each photon of 1
        flux_sq = np.full((8, 8), m)
        r = preview_loop.needed_radius(flux, flux_sq, covered, 0.03)
        assert r == pytest.approx(math.sqrt(4 / (3 * math.pi * m * 0.03 ** 2)), rel=1e-6)
        assert preview_loop.gather_level(flux, flux_sq, covered, 0.03) == level


# ----------------------------------------------------------------------------- Specular View

def _glossy_cornell():
    """The Cornell box with a metallic floor (roughness 0.3), Specular View, 64^2."""
    from photon_gather.gpu_passes import view_gather
    made = scenes.cornell_box()
    mat = scenes.make_material("FloorMetal", scenes.WHITE)
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Metallic"].default_value, bsdf.inputs["Roughness"].default_value = 1.0, 0.3
    made["Floor"].data.materials.clear()
    made["Floor"].data.materials.append(mat)
    objects = [o for o in made.values() if o.type == "MESH"]
    bake_helpers.select_only(objects)
    bake_helpers.configure(resolution=64, specular="VIEW", processes=1)
    return made, objects, view_gather


def _floor_and_walls(ctl, view_gather):
    group = ctl.job.groups[0]
    lut = view_gather.chart_materials(group.records, group.chart_ids)
    sid = group.maps.surface_id
    names = [m.name for m in ctl.job.engine.scene.materials]
    floor = (sid > 0) & (lut[sid] == names.index("FloorMetal"))
    return floor, (sid > 0) & ~floor


def test_view_preview_follows_the_camera_without_retracing():
    """Specular View: the preview keeps the photons' direction reservoirs, and moving the
    camera (headless: the eye is the scene camera's) gathers the same photons again for
    the new eye at the next tick: the metallic floor's texels change, the diffuse walls'
    stay bit-identical (their View is kd E/pi, no direction), nothing is re-traced."""
    made, objects, view_gather = _glossy_cornell()
    ctl = _controller(objects, 3)
    try:
        while not ctl.workers.done():
            ctl.tick()
        while ctl.session.step(force=True) is None:
            pass
        ctl.tick()
        assert ctl.workers.totals().dirs is not None
        image = made["Floor"].photon_gather.lightmap
        ctl._apply(ctl.session.frame.rgba, preview._frame_stats(ctl.session.frame))
        a = images_mod.read_pixels(image)[..., :3].copy()
        photons = ctl.frame_stats["photons"]
        made["Camera"].location = (0.4, -1.2, 0.9)
        bpy.context.view_layer.update()
        ctl.mark_dirty()
        assert ctl.check_edits(bpy.context, force=True) is None  # a camera: no restart
        assert ctl.tick()  # the new eye's picture, at once
        b = images_mod.read_pixels(image)[..., :3]
        floor, walls = _floor_and_walls(ctl, view_gather)
        assert floor.sum() > 50 and walls.sum() > 50
        # The same camera move changes the VIEW bake's floor by 10 %+ on average
        # (tests/test_specular.py): the preview's, the same estimator, too.
        assert np.mean(np.abs(a[floor] - b[floor]) / np.maximum(a[floor], 1e-9)) > 0.1
        assert np.array_equal(a[walls], b[walls])
        assert ctl.frame_stats["photons"] == photons and ctl.restarts == 0
        assert ctl.workers.rounds_done() == 3
        # That picture was the quick one (the eye moving); once the eye has stood still
        # VIEW_SETTLE_SECONDS the full one follows, from the same photons.
        quick = ctl.session.frame
        assert quick.quick > 0
        time.sleep(preview_loop.VIEW_SETTLE_SECONDS)
        full = ctl.session.step()
        assert full is not None and full.quick == 0 and full.photons == quick.photons
        assert full.eye == quick.eye
        assert any(not np.array_equal(x, y) for x, y in zip(full.rgba, quick.rgba))
    finally:
        ctl.close()


def test_keep_of_a_view_preview_equals_a_view_bake_of_the_same_rounds():
    """Keep of a Specular View preview: the bake's View lightmap of the same rounds (the
    reservoirs merged per worker and round, as the bake merges its rounds: the same
    kept photons; float32 rounding of sums taken in another order), for the scene camera
    as it is at Keep."""
    made, objects, _ = _glossy_cornell()
    ctl = _run(_controller(objects, 3, processes=2))
    made["Camera"].location = (0.4, -1.2, 0.9)  # Keep bakes for the camera as it is
    bpy.context.view_layer.update()
    preview._LAST = ctl
    assert bpy.ops.photon_gather.preview_keep() == {"FINISHED"}
    kept = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].astype(
        np.float64)
    job = _bake_rounds(objects, 3)
    assert job.engine.groups[0].dirs is not None
    reference = job.groups[0].rgba[..., :3].astype(np.float64)
    assert job.report.photons == ctl.totals.photons
    assert np.abs(kept - reference).max() <= 1e-5 * reference.max()


# ----------------------------------------------------------------------------- denoiser

def test_refreshes_denoise_as_the_bake_does():
    """Past the bake's AUTO threshold (DENOISE_PER_TEXEL_FACTOR x its photons per texel,
    charts of 64+ texels) the preview's picture is the bake's denoised lightmap of its
    photons: the last picture equals Keep's (the same gather and filter calls on the same
    photon map; float32 rounding of sums in another order: 1e-5 of the largest texel),
    and its noise figure Keep's (1e-4). Denoiser NONE refreshes with the kernel."""
    from photon_gather.engine import denoise
    if not denoise.available()[0]:
        pytest.skip("Open Image Denoise does not load here")
    made = scenes.cornell_box()
    objects = [o for o in made.values() if o.type == "MESH"]
    bake_helpers.select_only(objects)
    bake_helpers.configure(resolution=64, processes=1)
    ctl = _run(_controller(objects, 3))
    g = ctl.job.groups[0]
    assert denoise.photons_per_texel(ctl.totals.flux[0], ctl.totals.flux_sq[0],
                                     g.maps.surface_id, g.valid) >= \
        preview_loop.DENOISE_PER_TEXEL_FACTOR * denoise.MIN_PHOTONS_PER_TEXEL
    preview._LAST = ctl
    assert ctl.frame_stats["denoised"] and "denoised" in preview.status_line()
    shown = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3].astype(
        np.float64)
    noise = ctl.frame_stats["noise"]
    assert bpy.ops.photon_gather.preview_keep() == {"FINISHED"}
    kept = images_mod.read_pixels(made["Floor"].photon_gather.lightmap)[..., :3]
    assert np.abs(shown - kept).max() <= 1e-5 * kept.max()
    assert noise == pytest.approx(made["Floor"].photon_gather.lightmap.get(
        images_mod.NOISE_PROPERTY), rel=1e-4)
    # After a light edit the refreshes gather with the kernel for FAST_SECONDS (the edit
    # shows at the kernel's rate), then denoise again.
    ctl = _controller(objects, 0)
    try:
        while not ctl.frame_stats.get("denoised"):
            ctl.tick()
        _light_edit(ctl, lambda: setattr(made["CeilingLight"].data, "energy", 40.0))
        frames = ctl.frames_applied
        while ctl.frames_applied == frames:
            ctl.tick()
        assert not ctl.frame_stats["denoised"] and ctl.rescales == 1
        ctl.session.edit_time -= preview_loop.FAST_SECONDS  # as FAST_SECONDS later
        frames = ctl.frames_applied
        while ctl.frames_applied == frames:
            ctl.tick()
        assert ctl.frame_stats["denoised"]
    finally:
        ctl.close()
    bake_helpers.configure(denoiser="NONE")
    ctl = _run(_controller(objects, 3))
    assert not ctl.frame_stats["denoised"]
