"""The gather stage of one bake (``bake_run.BakeRun``): every lightmap image's photon map
gathered into irradiance (the surface gather, or the paper's one-radius UV gathers), the
direct term added for FULL lighting, the lightmap finished (E/pi, dilation), and the
bake's noise measured. Functions of the run's state; nothing here touches Blender."""
import functools
import time

import numpy as np

# Stages timed inside the gather (BakeReport.stage_seconds holds each once).
NESTED = ("denoise", "noise figure", "normal maps")


def gather(run):
    """Gather every group of ``run``, then estimate the noise (each round calls it)."""
    from . import lightmap

    start = time.perf_counter()
    stages = run.report.stage_seconds
    nested = sum(stages.get(k, 0.0) for k in NESTED)
    s = run.settings
    surface = s.gather_method == "SURFACE"
    for group in run.groups:
        maps = group.maps
        irradiance = gather_surface(run, group) if surface else gather_uv(run, group)
        if group.denoise:
            irradiance = denoise_group(run, group, irradiance)
        if group.shading is not None:
            irradiance = bend_indirect(run, group, irradiance)
        if s.lighting == "FULL":
            irradiance[maps.surface_id > 0] += direct_term(run, group)
        if s.specular != "VIEW" or run.scene.eye is None:  # the DIFFUSE quantity
            irradiance = without_diffuse(run, group, irradiance)
        group.irradiance = irradiance
        if group.layout is not None:
            group.rgba = resampled_image(group, s.chart_padding)
        elif s.specular != "VIEW":
            group.rgba = lightmap.finish(irradiance, _finish_ids(group), s.chart_padding)
    if s.specular == "VIEW":
        # After every image is gathered: the final gather through a glossy lobe looks
        # the light up in all of them.
        from ..gpu_passes import view_gather
        # Built once, and only when some texel takes the final gather.
        radiance = functools.lru_cache(maxsize=1)(lambda: view_gather.hit_radiance(run))
        for group in run.groups:
            # L toward the camera is stored as it is (finish divides by pi).
            group.rgba = lightmap.finish(np.pi * view_gather.apply(run, group, radiance),
                                         _finish_ids(group), s.chart_padding)
    noise_start = time.perf_counter()
    if surface and all(g.lum_a is not None for g in run.groups):
        # The denoised figure covers the images baked without the denoiser too (their
        # gathered halves, the same formula).
        if any(g.denoise for g in run.groups):
            estimate_noise_denoised(run)
        else:
            estimate_noise_surface(run)
        radii = np.concatenate([g.radius[g.maps.surface_id > 0] for g in run.groups])
        if radii.size and s.auto_kernel and not any(g.denoise for g in run.groups):
            run.report.radius_range = (int(radii.min()), int(np.median(radii)),
                                       int(radii.max()))
    else:
        estimate_noise(run)
    run.timed("noise figure", noise_start)
    # The gather's own seconds: the stages timed inside it are counted once, apart.
    run.timed("gather", start + sum(stages.get(k, 0.0) for k in NESTED) - nested)


def without_diffuse(run, group, irradiance):
    """``irradiance`` with the texels of materials that have no diffuse closure
    (MaterialInfo.diffuse False: a metal, glass, a Glossy BSDF) at 0: Cycles' DIFFUSE
    bake of them is black (the light they receive is not a diffuse surface's), and a
    lightmap times their base colour would make a metal glow."""
    dark = no_diffuse_texels(run.scene.materials, group)
    if dark is None:
        return irradiance
    out = np.array(irradiance, copy=True)
    out[dark] = 0.0
    return out


def no_diffuse_texels(materials, group):
    """(H, W) bool: the texels whose chart's material has no diffuse closure
    (``without_diffuse``), or None where there are none."""
    flags = [getattr(m, "diffuse", True) for m in materials]
    if all(flags):
        return None
    from ..gpu_passes import view_gather
    lut = view_gather.chart_materials(group.records, group.chart_ids)
    none = np.array([not f for f in flags] + [False])
    dark = none[np.where(lut >= 0, lut, len(flags))][group.maps.surface_id]
    return dark if dark.any() else None


def _finish_ids(group):
    """The surface ids lightmap.finish keeps: invalid texels (inside other geometry)
    take their chart's light from their valid neighbours, as the texels outside the
    chart do (dilation)."""
    sid = group.maps.surface_id
    return sid if group.valid is None else np.where(group.valid, sid, 0)


def resampled_image(group, padding):
    """The lightmap of a user layout baked in an internal atlas (engine/resample.py):
    the finished internal irradiance resampled into the user's texels, then dilated
    there as any lightmap (texels without a valid internal source are filled too)."""
    from . import lightmap

    layout = group.layout
    if layout.index is None:
        layout.settle(group.maps.surface_id, group.valid, np.concatenate(group.chart_ids),
                      group.maps.coverage)
    sid = np.where(layout.valid, layout.maps.surface_id, 0)
    return lightmap.finish(layout.apply(group.irradiance), sid, padding)


def _delivered(group, arrays):
    """A noise figure's tuple of one image as delivered: resampled into the user's
    layout where the group bakes in an internal atlas."""
    return arrays if group.layout is None else group.layout.noise_group(arrays)


def _surface_inputs(group, s, n_max):
    """The seam distances and the object index per texel (1-based, from the chart ids
    of each record) the surface gather needs, computed once per group."""
    from . import atlas

    from ..gpu_passes import surface_gather
    maps = group.maps
    segments = [atlas.seam_segments(r.triangles, uv, r.positions, ids, s.normal_threshold)
                for r, uv, ids in zip(group.records, group.uvs, group.chart_ids)]
    group.seams = surface_gather.seam_distance(np.concatenate(segments),
                                               maps.surface_id.shape, n_max)
    top = max([int(maps.surface_id.max())] + [int(i.max()) for i in group.chart_ids
                                               if len(i)])
    owner = np.zeros(top + 1, dtype=np.int64)
    for k, ids in enumerate(group.chart_ids):
        owner[np.unique(ids)] = k + 1
    group.objects = owner[maps.surface_id]


def gather_surface(run, group):
    """The default gather (gpu_passes.surface_gather): a radius per texel, across UV
    seams, invalid texels left out; the float64 reference where there is no GL context."""
    s = run.settings
    maps = group.maps
    if s.kernel_shape != "EPANECHNIKOV":
        run.warnings.add(f"The surface gather filters with the Epanechnikov kernel; the "
                         f"{s.kernel_shape.title()} kernel needs Gather: GPU Loop, GPU "
                         "Blend or CPU")
    n_min, n_max = _kernel_radii(s)
    if group.seams is None:
        _surface_inputs(group, s, n_max)
    target_noise = s.target_noise
    group.denoise = run.denoiser == "OIDN" and _denoise_fits(run, group)
    if group.denoise:
        from . import denoise
        n_min, n_max, target_noise = denoise.input_gather(n_min, n_max, target_noise)
    result = _run_surface(run, group, n_min, n_max, target_noise)
    run.report.gather_method = "SURFACE" if result.method_used == "GPU" else "NUMPY"
    group.radius, group.lum_a = result.radius, result.lum_a
    covered = maps.surface_id > 0
    run.report.seam_texels = float(result.world.sum()) / max(int(covered.sum()), 1)
    return result.irradiance.astype(np.float64)


def _kernel_radii(s):
    """(n_min, n_max) of the surface gather for the settings' kernel."""
    return (1, s.max_kernel_radius) if s.auto_kernel else (s.kernel_radius, s.kernel_radius)


def _run_surface(run, group, n_min, n_max, target_noise):
    """One surface gather of the group's photon map (GPU, or the float64 reference where
    there is no GL context, with a warning)."""
    from ..gpu_passes import gl_context, surface_gather

    s, maps = run.settings, group.maps
    args = (group.flux, maps.area, maps.surface_id, maps.normal, maps.position,
            maps.coverage)
    kwargs = dict(flux_sq=group.flux_sq, flux_a=group.flux_a, valid=group.valid,
                  n_min=n_min, n_max=n_max, target_noise=target_noise,
                  normal_threshold=s.normal_threshold, seams=group.seams,
                  objects=group.objects)
    result = surface_gather.gather_surface(*args, **kwargs)
    if result is None:
        # No GL context: the float64 reference, the same lightmap (slower).
        result = surface_gather.gather_surface_numpy(*args, **kwargs)
        run.warnings.add(
            f"OpenGL unavailable ({gl_context.failure_reason()}): used the numpy "
            + ("texel maps and numpy gather" if run.gl_warning else "gather"))
    return result


def _direction_radius(run, group):
    """The kernel radius per texel the directions are gathered with: the bake's own
    (the surface gather's per-texel radius, or the fixed radius of the UV gathers); a
    denoised image gathers its photon map at radius 0, so its directions take the
    radius the kernel-only bake would choose (one more surface gather)."""
    s = run.settings
    shape = group.maps.surface_id.shape
    if s.gather_method != "SURFACE":
        return np.full(shape, max(int(s.kernel_radius), 1))
    if not group.denoise and group.radius is not None:
        return group.radius
    return _run_surface(run, group, *_kernel_radii(s), s.target_noise).radius


def gather_directional(run):
    """settings.directional, once after the last round: every group's directional maps
    (``directional_maps``)."""
    if run.settings.directional == "NONE":
        return
    for group in run.groups:
        group.directional = directional_maps(run, group)


def directional_maps(run, group):
    """The group's extra images (directional.encode of E/pi and the photons' mean
    directions, gathered with the bake's kernel), dilated like the lightmap; None where
    the photons carry no directions (the live preview's Keep), with a warning."""
    from . import directional, lightmap

    s, maps = run.settings, group.maps
    sid = maps.surface_id if group.valid is None else np.where(group.valid, maps.surface_id, 0)
    if group.dir_sums is None:
        run.warnings.add(f"Lightmap '{group.image_name}': no photon directions were "
                         "collected (the live preview keeps none), so no directional maps "
                         "were written; bake to write them")
        return None
    start = time.perf_counter()
    radius = _direction_radius(run, group)
    d = directional.gather_ratio(group.flux, group.dir_sums, maps.surface_id, maps.normal,
                                 group.valid, radius, s.normal_threshold)
    if group.first_dir_sums is not None and group.direct is not None:
        first_sums, first_flux, hits = group.first_dir_sums
        first_radius = directional.first_hit_radius(hits, maps.surface_id, maps.normal,
                                                    group.valid, s.normal_threshold)
        first = directional.gather_ratio(first_flux, first_sums, maps.surface_id, maps.normal,
                                         group.valid, first_radius, s.normal_threshold)
        d = directional.mean_direction(group.irradiance, d, first, scatter(group))
    images = directional.encode(s.directional, group.irradiance / np.pi, d, maps.normal)
    out = []
    for image, fill in zip(images, directional.neutral(s.directional)):
        image[sid == 0] = 0.0
        grown, grown_sid = lightmap.dilate(image, sid, s.chart_padding)
        grown[grown_sid == 0] = fill
        out.append(grown.astype(np.float32))
    run.timed("directional", start)
    return out


def gather_uv(run, group):
    """The paper's UV-space gathers (LOOP, BLEND, NUMPY): one radius for the bake,
    stopped at every chart border; invalid texels left out."""
    from ..gpu_passes import gather as gather_mod

    s = run.settings
    maps = group.maps
    flux, area = group.flux, maps.area
    if group.valid is not None:
        flux = np.where(group.valid[..., None], flux, 0.0)
        area = np.where(group.valid, area, 0.0)
    result = gather_mod.gather(flux, area, maps.surface_id, maps.normal, s.kernel_radius,
                               s.normal_threshold, s.kernel_shape, s.gather_method)
    gl_warning = run.gl_warning
    if result.warning and gl_warning:
        # No GL context: one warning for both stages, not one per stage.
        run.warnings.add(result.warning.replace(
            "used the numpy gather", "used the numpy texel maps and numpy gather"))
    elif result.warning or gl_warning:
        run.warnings.add(result.warning or gl_warning)
    run.report.gather_method = result.method_used
    return result.irradiance.astype(np.float64)


def bend_indirect(run, group, irradiance):
    """The photons' irradiance about the smooth normal scaled to the normal-mapped one
    (normal_maps.scale_irradiance), by the photons' mean direction at each texel,
    gathered with the bake's kernel; the uniform model where no directions were
    collected (the live preview, a farm's tasks)."""
    from . import directional, normal_maps

    start = time.perf_counter()
    maps = group.maps
    bent, mapped = group.shading
    d = None
    if group.dir_sums is not None:
        d = directional.gather_ratio(group.flux, group.dir_sums, maps.surface_id, maps.normal,
                                     group.valid, _direction_radius(run, group),
                                     run.settings.normal_threshold)
    out = normal_maps.scale_irradiance(irradiance, maps.normal, d, bent, mapped,
                                       normal_maps.uncorrected_of(group.shading))
    run.timed("normal maps", start)
    return out


def _texel_normals(group, covered):
    """The covered texels' normals for the direct term: the normal-mapped ones where a
    material's normal map bends them (group.shading), else the smooth ones."""
    normals = group.maps.normal
    if group.shading is not None:
        bent, mapped = group.shading
        if bent.ndim == 3:
            normals = np.where(mapped[..., None], bent, normals)
        # sub-texel samples: the smooth normal, _shadowing_weight scales its cosine
    return normals[covered]


def _shadowing_weight(group, covered):
    """direct_lighting's per-source weight on normal-mapped texels: Cycles' bump
    shadowing term (normal_maps.shadowing) for the direction towards the source's
    centre (exact for a point light or a sun, the centre's for an area light or an
    emitting mesh); None where no texel is normal-mapped."""
    if group.shading is None:
        return None
    from . import lights as lights_mod, normal_maps

    bent, mapped = group.shading
    rows = mapped[covered]
    smooth, bent = group.maps.normal[covered][rows], bent[covered][rows]
    corrected = _corrected_rows(group, covered)
    corrected = corrected if np.ndim(corrected) == 0 else corrected[rows]

    def weight(source, points):
        out = np.ones(points.shape[0])
        towards = lights_mod.towards(source, points[rows])
        if bent.ndim == 2:
            out[rows] = normal_maps.shadowing(smooth, bent, towards, corrected)
        else:  # sub-texel samples: their mean cosine and shadowing over the smooth cosine
            out[rows] = normal_maps.cosine_weight(smooth, bent, towards, corrected)
        return out
    return weight


def _corrected_rows(group, covered):
    """(m,) per covered texel whether its material's Bump Map Correction is on (True
    where no material turns it off)."""
    from . import normal_maps
    off = normal_maps.uncorrected_of(group.shading)
    return True if off is None else ~off[covered]


def direct_term(run, group):
    """FULL lighting: the direct irradiance of every covered texel, computed once (a
    later round of a progressive bake reuses it: it does not change), each texel's
    direct flux capped by all the sources emit (``lights.direct_flux_cap``)."""
    if group.direct is None:
        group.direct = direct_irradiance(run, group)
    return group.direct


def direct_irradiance(run, group):
    """The direct irradiance (m, 3) of the m covered texels of ``group``, from the
    lights, emitters and the World, capped as ``direct_term`` says."""
    from . import lights as lights_mod
    from . import photon_tracing

    s = run.settings
    maps = group.maps
    covered = maps.surface_id > 0
    normals = _texel_normals(group, covered)
    readings = _readings(run, group, covered)
    direct = photon_tracing.direct_lighting(
        run.tscene, run.lights, run.emitters, maps.position[covered],
        normals, s.direct_samples, s.seed,
        point_objects=_texel_objects(run, group, maps.surface_id[covered]),
        weight=_read_weight(_shadowing_weight(group, covered),
                            readings, normals))
    world = getattr(getattr(run, "daylight", None), "world", None)
    if world is not None:
        direct = direct + world_direct(run, world, maps.position[covered], normals,
                                       _read_cosine(_bent_cosine(group, covered, normals),
                                                    readings, normals))
    cap = None if world is not None else lights_mod.direct_flux_cap(
        run.lights, run.emitters, run.scene_center, run.scene_radius, maps.area[covered])
    if cap is not None:
        direct = np.minimum(direct, cap[:, None])
    return direct


def _readings(run, group, covered):
    """(rows (m,), table (C + 1, 2, 3, N)) for the covered texels: each texel's row of
    what Cycles' DIFFUSE bake reads of its material's light by incidence (MaterialInfo.
    reading, an Oren-Nayar base; a row of ones for the rest), as ggx layer rows; None
    where no material has one."""
    from . import ggx
    infos = run.scene.materials
    if all(getattr(m, "reading", None) is None for m in infos):
        return None
    from ..gpu_passes import view_gather
    table = np.array([ggx.layer_row(1.0 if getattr(m, "reading", None) is None else m.reading,
                                    0.0) for m in infos] + [ggx.layer_row(1.0, 0.0)])
    lut = view_gather.chart_materials(group.records, group.chart_ids)
    rows = np.where(lut >= 0, lut, len(infos))[group.maps.surface_id[covered]]
    return rows, table


def _reading_at(readings, idx, look, normals):
    """(k, 3): the readings of texels idx (k,) for light from ``look`` (k, 3)."""
    from . import ggx
    rows, table = readings
    mu = np.clip(np.einsum("ij,ij->i", look, normals[idx]), 0.0, 1.0)
    k, _ = ggx.layer_lookup(table, rows[idx], mu)
    return k


def _read_weight(weight, readings, normals):
    """direct_lighting's per-source weight with the readings (``_readings``) of the
    direction towards the source's centre multiplied in (exact for a point light or a
    sun); ``weight`` unchanged where there are none."""
    if readings is None:
        return weight
    from . import lights as lights_mod
    every = np.arange(normals.shape[0])

    def read(source, points):
        towards = lights_mod.towards(source, points)
        r = _reading_at(readings, every, towards, normals)
        return r if weight is None else r * np.asarray(weight(source, points))[:, None]
    return read


def _read_cosine(cosine, readings, normals):
    """world_light.environment_irradiance's ``cosine`` with the readings per sampled
    direction multiplied in, (k, 3); ``cosine`` unchanged where there are none."""
    if readings is None:
        return cosine

    def read(idx, look):
        base = np.clip(np.einsum("ij,ij->i", look, normals[idx]), 0.0, None) \
            if cosine is None else cosine(idx, look)
        return base[:, None] * _reading_at(readings, idx, look, normals)
    return read


def _texel_objects(run, group, surface_ids):
    """(m,) the trace scene's object index (TraceScene.object_names) of texels of these
    surface ids (each chart lies on one object), for light linking; None where no light
    links."""
    if not any(l.receivers is not None for l in list(run.lights) + list(run.emitters or ())):
        return None
    names = {n: i for i, n in enumerate(run.tscene.object_names or [])}
    lookup = np.zeros(int(surface_ids.max(initial=0)) + 1, np.int64)
    for r, ids in zip(group.records, group.chart_ids):
        ids = np.asarray(ids, np.int64)
        ids = ids[(ids > 0) & (ids < lookup.size)]
        lookup[ids] = names.get(r.object_name or r.name, 0)
    return lookup[surface_ids]


def _bent_cosine(group, covered, normals):
    """world_light.environment_irradiance's ``cosine`` for the covered texels (their
    direct-term ``normals``): about the bent normal(s) with Cycles' shadowing term on
    normal-mapped texels (normal_maps.bent_cosine), max(0, n.w) elsewhere; None where
    no texel is normal-mapped."""
    if group.shading is None:
        return None
    from . import normal_maps

    bent, mapped = group.shading
    rows = mapped[covered]
    smooth, bent = group.maps.normal[covered], bent[covered]
    corrected = np.broadcast_to(_corrected_rows(group, covered), rows.shape)

    def cosine(idx, look):
        out = np.clip(np.einsum("ij,ij->i", look, normals[idx]), 0.0, None)
        r = np.flatnonzero(rows[idx])
        if r.size:
            t = idx[r]
            out[r] = normal_maps.bent_cosine(smooth[t], bent[t], look[r], corrected[t])
        return out
    return cosine


def world_direct(run, world, points, normals, cosine=None):
    """The World's direct irradiance at texel points (``world_light``), shadow rays on
    the trace scene's BVH; ``cosine``: environment_irradiance's (``_bent_cosine``)."""
    from . import photon_tracing, world_light

    eps = photon_tracing.EPS_RELATIVE * float(run.tscene.scene_radius)
    rng = np.random.default_rng(np.random.SeedSequence(int(run.settings.seed), spawn_key=(1 << 22,)))
    n = np.asarray(normals, dtype=np.float64)
    return world_light.environment_irradiance(
        world.env, np.asarray(points, dtype=np.float64) + n * eps, n,
        photon_tracing.make_visibility(run.tscene), rng, run.settings.direct_samples,
        cosine)


def estimate_noise(run):
    """The noise of a one-radius bake (``noise.estimate``: both halves gathered again at
    sampled texels)."""
    from . import noise

    s, r = run.settings, run.report
    estimate = noise.estimate(
        [(g.flux, g.flux_a, g.maps, g.irradiance) for g in run.groups],
        run.trace_result.photons_a / max(r.photons, 1), s.kernel_radius,
        s.normal_threshold, s.kernel_shape, seed=s.seed)
    _report_noise(run, estimate)


def estimate_noise_surface(run):
    """The noise of a surface-gather bake from the two photon halves, gathered with
    the same weights (``noise.estimate_from_halves``)."""
    from . import noise

    groups = []
    for g in run.groups:
        indirect = g.irradiance if g.direct is None else g.irradiance - scatter(g)
        # Whole texels (a renderer reads their centre; part-covered edge texels
        # average a sliver), valid ones.
        mask = (g.maps.surface_id > 0) & (g.maps.coverage >= 0.999)
        if g.valid is not None:
            mask &= g.valid
        groups.append(_delivered(g, (indirect @ noise.LUMA, g.lum_a,
                                     g.irradiance @ noise.LUMA, mask)))
    estimate = noise.estimate_from_halves(
        groups, run.trace_result.photons_a / max(run.report.photons, 1))
    _report_noise(run, estimate)


def _denoise_fits(run, group):
    """AUTO denoises an image that holds enough photons per texel, or per chart, for the
    network (denoise.photons_per_texel, MIN_CHART_PHOTONS) and whose charts give it
    room (denoise.charts_fit: Lightmap Pack's one island per face does not); OIDN asked
    for denoises every image."""
    from . import denoise

    if run.settings.denoiser == "OIDN":
        return True
    sid = group.maps.surface_id
    per_texel = denoise.photons_per_texel(group.flux, group.flux_sq, sid, group.valid)
    per_chart = per_texel * denoise.median_chart_texels(sid, group.valid)
    if per_texel < denoise.MIN_PHOTONS_PER_TEXEL and per_chart < denoise.MIN_CHART_PHOTONS:
        run.warnings.add(
            f"Lightmap '{group.image_name}': about {per_texel:.1f} photons per texel, too "
            f"few for the denoiser (it measures better from ~{denoise.MIN_PHOTONS_PER_TEXEL:g}"
            f", or ~{denoise.MIN_CHART_PHOTONS:,} in the median texel's chart, here "
            f"{per_chart:,.0f}): "
            "baked with the gather's kernel only (more photons let it denoise; "
            "Denoiser: Open Image Denoise forces it)")
        return False
    if denoise.charts_fit(group.maps.surface_id, group.valid):
        return True
    run.warnings.add(
        f"Lightmap '{group.image_name}': most of its UV charts are smaller than "
        f"{denoise.MIN_CHART_TEXELS} texels, too small for the denoiser: baked with the "
        "gather's kernel only (Denoiser: Open Image Denoise forces it)")
    return False


def denoise_group(run, group, irradiance):
    """The learned denoiser on one lightmap's gathered light (engine.denoise): chart
    by chart, level kept; the denoised halves are kept for the noise figure (timed
    apart: the report's "noise figure" stage)."""
    from . import denoise

    start = time.perf_counter()
    maps = group.maps
    out = denoise.denoise_image(irradiance, maps.surface_id, group.valid, maps.area)
    run.report.denoiser = "OIDN RTLightmap"
    run.timed("denoise", start)
    start = time.perf_counter()
    mask = (maps.surface_id > 0) & (maps.coverage >= 0.999)
    f = run.trace_result.photons_a / max(run.report.photons, 1)
    group.denoised_halves = denoise.denoise_halves(
        irradiance, out, group.lum_a, f, maps.surface_id, group.valid, maps.area, mask,
        seed=run.settings.seed)
    run.timed("noise figure", start)
    return out


def estimate_noise_denoised(run):
    """The noise figure of what is delivered: the denoised halves compared
    (denoise.denoised_noise); the direct term (FULL) adds to the level only. An image
    baked without the denoiser gives its gathered halves (the same formula)."""
    from . import denoise, noise

    f = run.trace_result.photons_a / max(run.report.photons, 1)
    groups = []
    for g in run.groups:
        level = g.irradiance @ noise.LUMA
        if g.denoise and g.denoised_halves is not None:
            groups.append(_delivered(g, (level,) + g.denoised_halves[1:]))
        elif not g.denoise and g.lum_a is not None and 0 < f < 1:
            gathered = level if g.direct is None else (g.irradiance - scatter(g)) @ noise.LUMA
            mask = (g.maps.surface_id > 0) & (g.maps.coverage >= 0.999)
            if g.valid is not None:
                mask &= g.valid
            groups.append(_delivered(g, (level, g.lum_a / f, (gathered - g.lum_a) / (1 - f),
                                         mask)))
    _report_noise(run, denoise.denoised_noise(groups, f))


def _report_noise(run, estimate):
    from . import noise

    s, r = run.settings, run.report
    r.noise = None if estimate is None else estimate.relative
    r.noise_sampling_error = None if estimate is None else estimate.sampling_error
    r.target_noise = s.target_noise
    r.photons_for_target = noise.photons_for_noise(r.photons, r.noise, s.target_noise)


def warn_black_objects(run, group):
    """A black lightmap is worse than no bake when it passes silently (stability
    suite): name every object whose charts got no texel, or whose texels got no
    light at all (normals facing away from every light, a light sealed in a mesh)."""
    sid = group.maps.surface_id
    lit = group.irradiance.max(axis=2) > 0
    dark = None
    if run.settings.specular != "VIEW" or run.scene.eye is None:
        dark = no_diffuse_texels(run.scene.materials, group)  # black by design
    for r, ids in zip(group.records, group.chart_ids):
        mine = np.isin(sid, np.unique(ids))
        if not mine.any():
            run.warnings.add(
                f"Object '{r.name}' has no lightmap texel (its UV charts are smaller than "
                "a texel); raise 'resolution' or give it more room in the UV layout")
        elif dark is not None and not (mine & ~dark).any():
            continue  # a metal's or glass's own lightmap: black as Cycles bakes it
        elif not lit[mine].any():
            run.warnings.add(
                f"Object '{r.name}': its lightmap is black (no light reached the side "
                "its normals face); if it should be lit, check that its normals point "
                "towards the light")


def scatter(group):
    """The direct term of a group as an (H, W, 3) map (it is kept per covered texel)."""
    out = np.zeros_like(group.irradiance)
    out[group.maps.surface_id > 0] = group.direct
    return out
