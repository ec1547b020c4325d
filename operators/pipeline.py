"""Plans and runs one bake: the adapter between Blender and the engine. It reads the
scene into the engine's ``SceneDescription`` (``scene_data``), lets the engine's
``BakeRun`` run the stages in the paper's order (``engine/bake_run.py``,
``engine/bake_gather.py``), and only then changes Blender (UV layers, images,
materials) inside a ``Transaction`` that puts everything back if any step fails or is
cancelled.

``BakeJob.steps()`` is a generator: each ``next()`` runs one stage and yields
``(fraction, message)``, so the modal operator can show progress and cancel between
stages (and inside the photon trace, which polls ``should_cancel``)."""
import time

import numpy as np

from ..engine import allocator, bake_run
from ..engine.bake_run import AtlasGroup, BakeReport, ENERGY_CUT_WARNING  # noqa: F401
from ..engine.errors import BakeError
from . import albedo_bake, scene_data, shaders

IMAGE_PREFIX = "PhotonGather"
# ob.photon_gather's pointers to the directional lightmaps (settings.directional), in
# directional.SUFFIXES order per mode (docs/interface.md).
DIRECTIONAL_POINTERS = {"DOMINANT": ("lightmap_dir",),
                        "SH_L1": ("lightmap_sh_l0", "lightmap_sh_l1n1", "lightmap_sh_l1_0",
                                  "lightmap_sh_l1p1")}
# Custom property on the scene: a short report of its last bake ("7 objects, 2.00 M
# photons, 5.4 s"), which the panel shows. Written with the lightmaps, inside the
# transaction, so a failed or cancelled bake keeps the previous one's.
LAST_BAKE_PROPERTY = "photon_gather_last_bake"


class Transaction:
    """Undo actions recorded while the bake changes Blender; ``rollback()`` runs them in
    reverse, so a failed or cancelled bake leaves the file as it was."""

    def __init__(self):
        self._undo = []

    def record(self, undo):
        self._undo.append(undo)

    def rollback(self):
        errors = []
        for undo in reversed(self._undo):
            try:
                undo()
            except Exception as exc:  # noqa: BLE001 - keep undoing the rest
                errors.append(str(exc))
        self._undo.clear()
        return errors

    def commit(self):
        self._undo.clear()


def selected_bake_objects(context):
    objects = [ob for ob in context.selected_objects if ob.type == "MESH"]
    if not objects:
        others = _unbakeable(context.selected_objects)
        raise BakeError("Nothing to bake: select one or more mesh objects" + (
            f" ({others[0]})" if others else ""))
    return objects


def _unbakeable(objects):
    """What to say of selected curve, text, surface and metaball objects: they cast
    shadows and bounce light (scene_data.read_instances), but a lightmap needs a mesh."""
    return [f"'{ob.name}' is a {ob.type.lower().replace('font', 'text')} object: convert it "
            "to a mesh (Object > Convert > Mesh) to bake its own lightmap; it casts shadows "
            "and bounces light as it is" for ob in objects
            if ob.type in scene_data.GEOMETRY_TYPES]


def _build_bvh(verts, tris):
    """The ray-cast structure the engine traces against: Blender's BVHTree."""
    from mathutils.bvhtree import BVHTree
    return BVHTree.FromPolygons(verts, tris, all_triangles=True)


class BakeJob:
    """One bake of the selected (or given) objects: Blender in, Blender out; the engine's
    ``BakeRun`` (``self.engine``) in between."""

    def __init__(self, context, settings, objects=None, should_cancel=None, threaded=False):
        self.context = context
        self.scene = context.scene
        self.view_layer = context.view_layer
        self.engine = bake_run.BakeRun(settings, should_cancel=should_cancel,
                                       threaded=threaded)
        self._objects = objects
        self.transaction = Transaction()
        self.write_files = True  # False: lightmaps stay in memory (the live preview)

    # -- the engine's state, for the operators, scripts and tests ----------------------
    settings = property(lambda self: self.engine.settings)
    report = property(lambda self: self.engine.report)
    warnings = property(lambda self: self.engine.warnings)
    lights = property(lambda self: self.engine.lights)
    emitters = property(lambda self: self.engine.emitters)
    tscene = property(lambda self: self.engine.tscene)
    trace_result = property(lambda self: self.engine.trace_result)
    records = property(lambda self: self.engine.scene.records)
    bake_records = property(lambda self: self.engine.scene.bake_records)
    materials = property(lambda self: self.engine.scene.materials)

    @property
    def groups(self):
        return self.engine.groups

    @groups.setter
    def groups(self, value):
        self.engine.groups = value

    def trace_scene(self):
        return self.engine.trace_scene()

    # -- the stages ----------------------------------------------------------------
    def steps(self):
        """Run the bake stage by stage; yields (fraction, message). On any exception,
        everything already changed is rolled back before the exception propagates."""
        engine = self.engine
        t0 = engine.t0 = time.perf_counter()
        allocator.settle()  # the stages' numpy temporaries reuse the heap's pages
        try:
            yield 0.0, "Reading the scene"
            self._read_scene()
            engine.check_cancel()
            yield 0.1, "Building lightmap UVs"
            self._build_uvs()
            engine.check_cancel()
            yield 0.2, "Rasterising texel maps"
            self._texel_maps()
            engine.check_cancel()
            yield 0.3, "Tracing photons"
            yield from engine.trace_and_gather()
            engine.check_cancel()
            yield 0.95, "Writing lightmaps and materials"
            self._commit()
            self.transaction.commit()
        except BaseException as exc:
            errors = self.transaction.rollback()
            if errors:
                # The operator says "nothing was changed" after a failure; where an undo
                # step itself failed that would be false, so say so (stability suite).
                raise BakeError(f"{exc}; undoing the partial bake also failed "
                                f"({'; '.join(errors)}), so the file may be partly changed: "
                                "revert it (File > Revert)") from exc
            raise
        finally:
            allocator.release()  # and the free ones go back to the system
        self.report.seconds = time.perf_counter() - t0
        self.report.warnings = list(self.warnings)
        yield 1.0, self.report.summary()

    def run(self):
        """Run to the end (background / batch) and return the BakeReport."""
        for _ in self.steps():
            pass
        return self.report

    def unwrap(self):
        """Only build and write the lightmap UV layer (the unwrap operator)."""
        try:
            self._read_scene(need_lights=False)
            self._build_uvs()
            for group in self.groups:
                for i, (r, uv) in enumerate(zip(group.records, group.uvs)):
                    self._write_uv_layer(r.ob.data, uv, r.loops, _base_uv(group, i))
            self.transaction.commit()
        except BaseException:
            self.transaction.rollback()
            raise
        return len(self.bake_records)

    # -- reading Blender into the engine's description ----------------------------------
    def _read_scene(self, need_lights=True):
        start = time.perf_counter()
        s = self.settings
        self.view_layer.update()  # objects linked since the last update join the layer
        objects = self._objects if self._objects is not None else \
            selected_bake_objects(self.context)
        if self._objects is None:
            self.report.skipped += _unbakeable(self.context.selected_objects)
        if not objects:
            raise BakeError("Nothing to bake: select one or more mesh objects")
        linked = scene_data.linked_problems(objects, s.uv_source)
        if linked:
            raise BakeError(
                f"Cannot bake data linked from a library: {'; '.join(linked)}. The file "
                "does not save changes to linked data, so the lightmap would be lost when "
                "it is opened again: make them local (Object > Relations > Make Local) or "
                "a library override with local materials, or bake them in their library "
                "file (linked objects that are not selected still cast shadows and bounce "
                "light)")
        depsgraph = self.context.evaluated_depsgraph_get()
        materials = shaders.MaterialTable(self.warnings)
        materials.view = s.specular == "VIEW"
        uv_names = (s.uv_map,) if s.uv_source == "EXISTING" else ()
        bake_names = {ob.name for ob in objects}
        records = []      # every visible mesh (casts shadows, bounces light)
        bake_records = []
        for ob in scene_data.visible_meshes(self.view_layer) + \
                [ob for ob in objects if not ob.visible_get()]:
            if any(r.ob == ob for r in records):
                continue
            leave_out, note = scene_data.ray_visibility(ob, ob.name in bake_names)
            if note:
                self.warnings.add(note)
            if leave_out:
                self.report.skipped.append(f"'{ob.name}' (invisible to diffuse and shadow "
                                           "rays: it lights and shadows nothing, as in Cycles)")
                continue
            record = scene_data.read_mesh(ob, depsgraph, materials, uv_names)
            if record is None:
                if ob.name in bake_names:
                    self.report.skipped.append(f"'{ob.name}' (mesh has no faces)")
                continue
            records.append(record)
            if ob.name in bake_names:
                bake_records.append(record)
        # Instances and curves, text, surfaces, metaballs: they cast shadows and bounce
        # light as Cycles renders them (never baked: a lightmap needs a mesh of its own).
        records += scene_data.read_instances(depsgraph, materials, self.warnings)
        # What stops no ray (only a Volume: opacity 0 everywhere) is left out of the
        # tracer, unless it is baked: a transparent face lying on a wall or floor would
        # otherwise carry the rays past that surface (cutout.CutoutCaster steps past).
        clear = {r.name for r in records if r not in bake_records
                 and all(materials.infos[int(m)].opacity <= 0.0
                         and materials.infos[int(m)].opacity_texture is None
                         for m in np.unique(r.material))}
        if clear:
            records = [r for r in records if r.name not in clear]
            self.report.skipped += [f"'{n}' (stops no light: only a Volume, not traced)"
                                    for n in sorted(clear)]
        # Base colours the albedo graph cannot follow: evaluated by Cycles (not for
        # an unwrap, which traces nothing).
        if need_lights:
            seconds = albedo_bake.bake_pending(self.context, records, materials,
                                               self.warnings)
            if seconds:
                self.engine.timed("base colours by Cycles", time.perf_counter() - seconds)
        scene_data.visibility_warnings(self.view_layer, objects, self.warnings)
        for ob in objects:
            if ob.type == "MESH" and not ob.material_slots:
                self.warnings.add(f"Object '{ob.name}' has no material: its lightmap is baked "
                                  "but cannot be shown until it has one")
        if not bake_records:
            raise BakeError("Nothing to bake: the selected objects have no faces")
        self.engine.scene = bake_run.SceneDescription(
            records=records, bake_records=bake_records, materials=materials.infos,
            build_bvh=_build_bvh, image_prefix=IMAGE_PREFIX, scene_name=self.scene.name,
            eye=scene_data.camera_eye(self.scene) if s.specular == "VIEW" else None)
        if need_lights:
            self.engine.scene.lights = scene_data.read_lights(self.view_layer, self.warnings)
            self.engine.scene.portals = scene_data.read_lights(self.view_layer, self.warnings,
                                                               portals=True)
            self._read_world()
            self.engine.prepare_lights()
        self.engine.choose_radius()
        self.engine.choose_denoiser()
        self.engine.timed("read scene", start)

    def _read_world(self):
        """The World's light (``scene_data.read_world``) when World Light is on; where
        there is none the report says why."""
        if not self.settings.world_light:
            if scene_data.world_emits(self.scene):
                self.report.skipped.append("the World's light (World Light is off)")
            return
        world, why = scene_data.read_world(self.scene, self.warnings)
        self.engine.scene.world = world
        if world is None and why != "no World":
            self.report.skipped.append(why)

    def _build_uvs(self):
        reshaped = self._reshaped_records()
        if not reshaped:
            self.engine.build_uvs()
            return
        self._build_uvs_through_modifiers(reshaped)

    def _reshaped_records(self):
        """UV source Generate: the records whose modifiers change the mesh's topology
        (Subdivision Surface, Mirror, Array, ...). A UV layer is stored on the base mesh,
        so their layout is packed there and read back through the modifiers."""
        if self.settings.uv_source != "GENERATE":
            return []
        return [r for r in self.bake_records if r.n_loops != len(r.ob.data.loops)
                or r.n_polygons != len(r.ob.data.polygons)]

    def _build_uvs_through_modifiers(self, reshaped):
        """xatlas packs the base meshes of ``reshaped`` (beside the other records as they
        are); each base layout then goes through its object's modifiers (held for one
        evaluation in the lightmap layer, ``scene_data.uvs_through_modifiers``, which
        puts the layer back as it was), and the bake runs on the evaluated
        mesh with those UVs, as Cycles bakes it. ``group.base_uvs`` keeps the base
        mesh's loop UVs, which the commit stores as the lightmap layer."""
        from ..engine import atlas

        d = self.engine.scene
        evaluated = {}  # id(base record) -> the evaluated record it stands in for
        original = d.bake_records
        swapped = []
        for r in original:
            if any(r is x for x in reshaped):
                base = scene_data.read_base_mesh(r.ob)
                if base is None:
                    raise BakeError(
                        f"Object '{r.name}': its base mesh has no faces (its modifiers make "
                        "them), so a generated lightmap UV layer has no corners to be stored "
                        "on; apply the modifiers, or bake with UV source Existing")
                evaluated[id(base)] = r
                r = base
            swapped.append(r)
        d.bake_records = swapped
        try:
            self.engine.build_uvs()
        finally:
            d.bake_records = original
        items, places = [], []
        for group in self.groups:
            group.base_uvs = [None] * len(group.records)
            for i, (r, uv) in enumerate(zip(group.records, group.uvs)):
                ev = evaluated.get(id(r))
                if ev is None:
                    continue
                loop_uv = np.zeros((len(r.ob.data.loops), 2), dtype=np.float32)
                loop_uv[r.loops.reshape(-1)] = np.asarray(uv).reshape(-1, 2)
                group.base_uvs[i] = loop_uv
                group.records[i] = ev
                items.append((ev.ob, loop_uv, ev.n_loops))
                places.append((group, i))
        through = scene_data.uvs_through_modifiers(self.context, items, self.settings.uv_map)
        res = self.settings.resolution
        for (group, i), loop_uv in zip(places, through):
            r = group.records[i]
            group.uvs[i] = loop_uv[r.loops]
            shared = atlas.shared_texels(r.triangles, group.uvs[i], res)
            if shared:
                names = ", ".join(f"{m.name} ({m.type.title().replace('_', ' ')})"
                                  for m in r.ob.modifiers if m.show_viewport)
                self.warnings.add(
                    f"Object '{r.name}': after its modifiers ({names}) {shared} lightmap "
                    "texels are covered by more than one face (mirrored or repeated copies "
                    "share the base mesh's UVs), so those copies show one light; apply the "
                    "modifiers to give each copy its own lightmap area")
        for group in self.groups:
            group.chart_ids = bake_run._chart_ids(group.records, group.uvs)
            if not any(u is not None for u in group.base_uvs):
                group.base_uvs = []

    def _texel_maps(self):
        self.engine.texel_maps()

    # -- the only stage that changes Blender ------------------------------------------
    def _commit(self):
        from . import images, material as material_mod

        start = time.perf_counter()
        s = self.settings
        tx = self.transaction
        self._check_directional_names()
        by_material = {}
        for group in self.groups:
            image = self._write_image(group)
            extra = self._write_directional(group)
            for i, (r, uv) in enumerate(zip(group.records, group.uvs)):
                ob = r.ob
                if s.uv_source == "GENERATE":
                    self._write_uv_layer(ob.data, uv, r.loops, _base_uv(group, i))
                for key, value in [("lightmap", image)] + extra:
                    old = getattr(ob.photon_gather, key)
                    if old != value:
                        tx.record(lambda ob=ob, key=key, old=old:
                                  setattr(ob.photon_gather, key, old))
                        setattr(ob.photon_gather, key, value)
                for slot in ob.material_slots:
                    if slot.material is not None:
                        by_material.setdefault(slot.material.name, (slot.material, []))[1].append(ob)
            if s.keep_debug_maps:
                self._write_debug_maps(group)
        for mat, obs in by_material.values():
            lightmaps = []
            for ob in obs:
                if ob.photon_gather.lightmap not in lightmaps:
                    lightmaps.append(ob.photon_gather.lightmap)
            snapshot = material_mod.snapshot_material(mat)
            tx.record(lambda mat=mat, snap=snapshot: material_mod.restore_material(mat, snap))
            # VIEW without a camera baked E/pi (warned): x base colour as DIFFUSE.
            material_mod.ensure_lightmap_nodes(
                mat, s.uv_map, lightmaps,
                view=s.specular == "VIEW" and self.engine.scene.eye is not None)
            if len(lightmaps) > 1:
                for ob in obs:
                    old = ob.get(material_mod.INDEX_PROPERTY)
                    tx.record(lambda ob=ob, old=old: _restore_prop(ob, material_mod.INDEX_PROPERTY, old))
                    material_mod.set_object_lightmap_index(ob, lightmaps.index(ob.photon_gather.lightmap))
        self.report.objects = len(self.bake_records)
        self.report.images = len(self.groups)
        self.engine.timed("write", start)

    def _pixels_image(self, name, rgba):
        """The float image ``name`` holding ``rgba`` (an earlier bake's reused), every
        change recorded in the transaction; (image, the earlier one or None)."""
        import bpy

        from . import images

        tx = self.transaction
        existing = bpy.data.images.get(name)
        if existing is not None:
            old_pixels = images.read_pixels(existing)
            old_path = existing.filepath_raw

            def undo(image=existing, pixels=old_pixels, path=old_path):
                if tuple(image.size) != (pixels.shape[1], pixels.shape[0]):
                    image.scale(pixels.shape[1], pixels.shape[0])
                image.pixels.foreach_set(pixels.reshape(-1))
                image.filepath_raw = path
                image.update()
            tx.record(undo)
        image = images.make_lightmap_image(name, rgba, existing=existing)
        if existing is None:
            tx.record(lambda image=image: bpy.data.images.remove(image))
        return image, existing

    def _check_directional_names(self):
        """A directional map named like another lightmap of this bake (an object named
        'Wall_dir' beside 'Wall' in a per-object atlas) would overwrite it: refused,
        before anything is written."""
        from ..engine import directional

        lightmaps = {g.image_name for g in self.groups}
        for group in self.groups:
            for suffix in directional.SUFFIXES.get(self.settings.directional, ()):
                if group.image_name + suffix in lightmaps:
                    raise BakeError(
                        f"The directional map '{group.image_name + suffix}' would overwrite "
                        "the lightmap of that name; rename the object, or use the scene "
                        "atlas")

    def _write_directional(self, group):
        """The group's directional lightmaps (settings.directional) as EXRs beside the
        lightmap, named <lightmap><suffix> (directional.SUFFIXES): [(pointer, image)] for
        ob.photon_gather; with 'NONE' every pointer is cleared (an earlier bake's maps
        would not match the new lightmap)."""
        from ..engine import directional

        from . import images

        mode = self.settings.directional
        cleared = [(key, None) for m, keys in DIRECTIONAL_POINTERS.items() if m != mode
                   for key in keys]
        if mode == "NONE" or group.directional is None:
            return cleared + [(key, None) for key in DIRECTIONAL_POINTERS.get(mode, ())]
        out = []
        for key, suffix, rgba in zip(DIRECTIONAL_POINTERS[mode], directional.SUFFIXES[mode],
                                     group.directional):
            image, _ = self._pixels_image(group.image_name + suffix, rgba)
            path = images.save_lightmap(image, self.settings.output_dir) \
                if self.write_files else ""
            if path:
                self.report.paths.append(path)
            out.append((key, image))
        return cleared + out

    def _write_image(self, group):
        from . import images

        tx = self.transaction
        image, existing = self._pixels_image(group.image_name, group.rgba)
        if existing is not None:
            old = existing.get(images.NOISE_PROPERTY)
            tx.record(lambda image=image, old=old: _restore_prop(image, images.NOISE_PROPERTY, old))
        if self.report.noise is not None:
            image[images.NOISE_PROPERTY] = float(self.report.noise)
        elif images.NOISE_PROPERTY in image:
            del image[images.NOISE_PROPERTY]
        scene = self.scene
        old_summary = scene.get(LAST_BAKE_PROPERTY)
        tx.record(lambda scene=scene, old=old_summary: _restore_prop(scene, LAST_BAKE_PROPERTY, old))
        scene[LAST_BAKE_PROPERTY] = self._last_bake_summary()
        path = images.save_lightmap(image, self.settings.output_dir) if self.write_files else ""
        if path:
            self.report.paths.append(path)
        return image

    def _last_bake_summary(self):
        """Objects, photons and seconds of this bake (LAST_BAKE_PROPERTY); the seconds
        run until its lightmaps are written."""
        count = len(self.bake_records)
        seconds = time.perf_counter() - self.engine.t0
        return (f"{count} object{'s' * (count != 1)}, {self.report.photons / 1e6:.2f} M photons, "
                f"{seconds:.1f} s")

    def _write_uv_layer(self, mesh, uv, loops, base_uv=None):
        """Store the lightmap layer on ``mesh``: the corner UVs ``uv`` at ``loops``, or,
        for a mesh whose modifiers change its topology, ``base_uv`` (its own loops')."""
        name = self.settings.uv_map
        layer = mesh.uv_layers.get(name)
        if base_uv is not None:
            loop_uv = np.asarray(base_uv, dtype=np.float32)
        else:
            loop_uv = np.zeros((len(mesh.loops), 2), dtype=np.float32)
            loop_uv[loops.reshape(-1)] = uv.reshape(-1, 2)
        if layer is None:
            active = mesh.uv_layers.active.name if mesh.uv_layers.active else None
            render = next((l.name for l in mesh.uv_layers if l.active_render), None)
            layer = mesh.uv_layers.new(name=name, do_init=False)
            if layer is None:
                raise BakeError(f"Mesh '{mesh.name}' cannot take another UV layer (Blender "
                                "allows 8); remove one or use UV source Existing")
            if active is not None:
                mesh.uv_layers.active = mesh.uv_layers[active]
            if render is not None:
                mesh.uv_layers[render].active_render = True

            def undo(mesh=mesh, name=name):
                if name in mesh.uv_layers:
                    mesh.uv_layers.remove(mesh.uv_layers[name])
            self.transaction.record(undo)
        else:
            old = np.empty(len(mesh.loops) * 2, dtype=np.float32)
            layer.uv.foreach_get("vector", old)
            self.transaction.record(
                lambda mesh=mesh, name=name, old=old: mesh.uv_layers[name].uv.foreach_set("vector", old))
        layer.uv.foreach_set("vector", loop_uv.reshape(-1))
        mesh.update()

    def _write_debug_maps(self, group):
        import bpy

        from . import images

        maps = group.maps
        h, w = maps.area.shape
        layers = {
            "area": np.repeat(maps.area[..., None], 3, axis=2),
            "normal": maps.normal * 0.5 + 0.5 * (maps.surface_id > 0)[..., None],
            "position": maps.position,
            "surface_id": np.repeat(maps.surface_id[..., None].astype(np.float64), 3, axis=2),
            # A layout baked in an internal atlas (engine/resample.py): resampled.
            "photon_flux": group.flux if group.layout is None else group.layout.apply(group.flux),
        }
        for key, rgb in layers.items():
            rgba = np.concatenate([rgb, np.ones((h, w, 1))], axis=2).astype(np.float32)
            name = f"{group.image_name}_{key}"
            existing = bpy.data.images.get(name)
            image = images.make_lightmap_image(name, rgba, existing=existing)
            if existing is None:
                self.transaction.record(lambda image=image: bpy.data.images.remove(image))



def _restore_prop(ob, key, old):
    if old is None:
        if key in ob:
            del ob[key]
    else:
        ob[key] = old


def _base_uv(group, i):
    """The base mesh's loop UVs of record ``i`` where its layout went through modifiers
    that change the topology (``BakeJob._build_uvs_through_modifiers``), else None."""
    return group.base_uvs[i] if group.base_uvs else None
