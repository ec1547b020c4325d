"""The live preview (issue 12) on the demo Cornell box: what the user feels and how it
converges. Prints the numbers; asserts nothing.

    .venv/bin/python benchmarks/preview.py [--ticks 256 512 1024] [--seconds 10]
                                           [--error 20] [--pictures DIR] [--skip-error]

1. **The UI path** at each resolution (scene atlas; the modal operator's own code:
   ``preview.Controller`` with the gather server, ticked every 50 ms as the modal timer
   does): time to the first picture (from pressing the toggle: scene read, atlas, texel
   maps, worker and server start, first round, first gather), refresh rate (pictures per
   second after the first), the main thread's tick times (median, p99, max: edit check +
   copying a finished picture into the images), and the server's gather seconds.
2. **Error against time** (``--error S``; 336^2 scene atlas, ~128^2 per object, the
   headline benchmark's layout): the headless loop (the same refresh, in-process) for S
   seconds, every refresh's relative RMSE of the luminance against a reference bake
   (``--reference`` M photons, 10 by default, target noise 1 %, cached in
   benchmarks/cache/ or ``--cache``), TIME bakes of 5, 10 and S s for comparison, and
   the error of the picture shown at each of those times. ``--pictures DIR`` writes the
   preview's atlas at 1, 5 and 20 s (tone-mapped PNG).
3. **Specular View** (``--view S``; 336^2, the floor made metallic, roughness 0.4): the
   headless loop for S seconds with specular DIFFUSE, then VIEW (refreshes, their
   seconds, photons), then the camera moved five times: how long each new picture (the
   view gather of the same photons for the new eye, quick while it moves) takes, and
   the full picture once it stops.
"""
import argparse
import importlib.util
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("photon_gather_batch", ROOT / "batch.py")
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    package = batch.load_package()
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "demo" / "cornell_box.blend"))
    if not hasattr(bpy.types.Scene, "photon_gather"):
        package.register()
    return bpy


def _objects(bpy):
    objects = [ob for ob in bpy.context.scene.objects if ob.type == "MESH"]
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob in objects)
    bpy.context.view_layer.objects.active = objects[0]
    return objects


def ui_path(bpy, res, seconds, edit=False):
    from photon_gather.operators import preview
    from photon_gather.operators.properties import to_settings
    objects = _objects(bpy)
    settings = to_settings(bpy.context.scene.photon_gather, resolution=res)
    t0 = time.perf_counter()
    ctl = preview.Controller(bpy.context, settings, objects, use_server=True)
    setup = time.perf_counter() - t0
    ticks, frames, gathers = [], [], []
    edit_at = restart_ticks = None
    edit_latency = None
    lamp = bpy.data.objects.get("CeilingLight")
    try:
        while time.perf_counter() - t0 < setup + seconds:
            if edit and edit_at is None and frames and time.perf_counter() - t0 > frames[0] + 2:
                # An edit as the user makes it: the light moves, depsgraph_update_post
                # marks the preview dirty, the next ticks re-read and restart.
                lamp.location.x += 0.2
                bpy.context.view_layer.update()
                ctl.mark_dirty()
                edit_at, restarts = time.perf_counter(), ctl.restarts
            start = time.perf_counter()
            kind = ctl.check_edits(bpy.context)
            changed = ctl.tick()
            ticks.append(time.perf_counter() - start)
            if kind is not None:
                restart_ticks = ticks[-1]
            if changed:
                frames.append(time.perf_counter() - t0)
                gathers.append(ctl.frame_stats["gather_seconds"])
                if edit_at is not None and edit_latency is None and ctl.restarts > restarts:
                    edit_latency = time.perf_counter() - edit_at
            time.sleep(max(0.0, 0.05 - (time.perf_counter() - start)))
        stats = dict(ctl.frame_stats)
    finally:
        ctl.close()
    ticks = np.array(ticks) * 1000
    rate = (len(frames) - 1) / (frames[-1] - frames[0]) if len(frames) > 1 else 0.0
    # The fast phase (preview_loop.FAST_SECONDS from the first picture): its pictures
    # per second after the first.
    from photon_gather.engine import preview_loop
    fast = [f for f in frames if f < frames[0] + preview_loop.FAST_SECONDS] if frames else []
    fast_rate = (len(fast) - 1) / (fast[-1] - fast[0]) if len(fast) > 1 else 0.0
    if not ticks.size:
        ticks = np.zeros(1)
    print(f"{res}^2: setup {setup:.2f} s, first picture "
          f"{frames[0] if frames else float('nan'):.2f} s, {len(frames)} pictures in "
          f"{seconds:.0f} s after setup = {rate:.2f} refreshes/s after the first "
          f"({fast_rate:.2f}/s over the {len(fast)} in the {preview_loop.FAST_SECONDS:g} s "
          "from the first); "
          f"gather {np.median(gathers) if gathers else 0:.2f} s median; main-thread tick "
          f"median {np.median(ticks):.2f} ms, p99 {np.percentile(ticks, 99):.2f} ms, "
          f"max {ticks.max():.2f} ms over {ticks.size} ticks; at the end "
          f"{stats.get('photons', 0) / 1e6:.2f} M photons, noise "
          f"{(stats.get('noise') or 0):.1%}", flush=True)
    if edit:
        print(f"  moved the light: restart tick {restart_ticks * 1000:.0f} ms (re-read of the "
              f"lights, workers forked again), new picture {edit_latency:.2f} s after the edit"
              if edit_latency else "  moved the light: no new picture in time", flush=True)


def view_path(bpy, seconds, res=336):
    from photon_gather.operators import preview
    from photon_gather.operators.properties import to_settings
    objects = _objects(bpy)
    mat = bpy.data.objects["Floor"].active_material
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    saved = bsdf.inputs["Metallic"].default_value, bsdf.inputs["Roughness"].default_value
    bsdf.inputs["Metallic"].default_value, bsdf.inputs["Roughness"].default_value = 1.0, 0.4
    cam = bpy.context.scene.camera
    home = cam.location.copy()
    try:
        for spec in ("DIFFUSE", "VIEW"):
            settings = to_settings(bpy.context.scene.photon_gather, resolution=res,
                                   specular=spec)
            ctl = preview.Controller(bpy.context, settings, objects, use_server=False)
            frames, moves = [], []
            try:
                ctl.follow_eye(bpy.context)
                t0 = time.perf_counter()
                while time.perf_counter() - t0 < seconds:
                    f = ctl.session.step()
                    if f is not None:
                        frames.append((time.perf_counter() - t0, f.gather_seconds, f.photons))
                for _ in range(5 if spec == "VIEW" else 0):
                    cam.location.x += 0.3
                    bpy.context.view_layer.update()
                    t = time.perf_counter()
                    ctl.follow_eye(bpy.context)
                    ctl.session.step()
                    moves.append(time.perf_counter() - t)
                if moves:  # the eye stopped: the full picture after the quick ones
                    t = time.perf_counter()
                    while ctl.session.frame.quick:
                        ctl.session.step()
                    settled = time.perf_counter() - t
                    orbit = _orbit(bpy, ctl, cam, ORBIT_SECONDS)
            finally:
                ctl.close()
                cam.location = home
            rate = (len(frames) - 1) / (frames[-1][0] - frames[0][0]) if len(frames) > 1 else 0
            print(f"{res}^2 {spec}: {len(frames)} refreshes in {seconds:g} s ({rate:.2f}/s "
                  f"after the first), median refresh {np.median([f[1] for f in frames]):.2f} s, "
                  f"{frames[-1][2] / 1e6:.2f} M photons", flush=True)
            if moves:
                print("  camera moved: the new eye's (quick) picture in "
                      + ", ".join(f"{m:.2f} s" for m in moves)
                      + f"; the full one {settled:.2f} s after the last", flush=True)
                lat, refreshes = orbit
                print(f"  orbit ({ORBIT_SECONDS:g} s, the camera moved every 0.1 s): "
                      f"{len(lat)} moves, the new eye's picture median "
                      f"{np.median(lat):.2f} s, max {max(lat):.2f} s; {refreshes} refreshes "
                      "meanwhile", flush=True)
    finally:
        bsdf.inputs["Metallic"].default_value, bsdf.inputs["Roughness"].default_value = saved


ORBIT_SECONDS = 4.0


def _orbit(bpy, ctl, cam, seconds):
    """The camera moved every 0.1 s for ``seconds`` while the loop steps (refreshes may
    run between moves): per move the seconds until the picture is for the new eye, and
    the refreshes (new photons) meanwhile."""
    lat, photons, refreshes = [], ctl.session.frame.photons, 0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        cam.location.x -= 0.05
        bpy.context.view_layer.update()
        t = time.perf_counter()
        eye = tuple(ctl.follow_eye(bpy.context))
        while ctl.session.frame.eye != eye:
            ctl.session.step()
        lat.append(time.perf_counter() - t)
        while time.perf_counter() < t + 0.1:
            ctl.session.step()
        if ctl.session.frame.photons != photons:
            photons, refreshes = ctl.session.frame.photons, refreshes + 1
    return lat, refreshes


def _lum(rgb):
    from photon_gather.engine.lights import LUMINANCE
    return np.asarray(rgb, np.float64)[..., :3] @ np.asarray(LUMINANCE)


def _mask(group):
    m = (group.maps.surface_id > 0) & (group.maps.coverage >= 0.999)
    return m if group.valid is None else m & group.valid


def _error(rgba, ref, mask):
    a, b = _lum(rgba)[mask], ref[mask]
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.mean(b))


def _png(bpy, rgba, path):
    lum = _lum(rgba)
    scale = 1.0 / max(np.percentile(lum[lum > 0], 99), 1e-12) if (lum > 0).any() else 1.0
    rgb = np.clip(rgba[..., :3] * scale, 0, 1) ** (1 / 2.2)
    out = np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=2).astype(np.float32)
    h, w = out.shape[:2]
    image = bpy.data.images.new(pathlib.Path(path).stem, w, h, alpha=True)
    image.pixels.foreach_set(out.reshape(-1))
    image.filepath_raw = str(path)
    image.file_format = "PNG"
    image.save()
    bpy.data.images.remove(image)


def error_vs_time(bpy, seconds, pictures=None, cache=None, reference=10):
    from photon_gather.operators import pipeline, preview
    from photon_gather.operators.properties import to_settings
    objects = _objects(bpy)
    props = bpy.context.scene.photon_gather
    res = 336
    cache = pathlib.Path(cache) if cache else ROOT / "benchmarks" / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    settings = to_settings(props, resolution=res)
    ctl = preview.Controller(bpy.context, settings, objects, use_server=False)
    mask = _mask(ctl.job.groups[0])
    # Keyed by the layout (surface ids of the atlas): a reference from other code that
    # lays the atlas out differently is not compared texel by texel.
    import hashlib
    layout = hashlib.sha1(np.ascontiguousarray(ctl.job.groups[0].maps.surface_id).tobytes())
    ref_path = cache / (f"preview_reference_cornell_{res}_{reference:g}M_t01_"
                        f"{layout.hexdigest()[:12]}.npz")
    if ref_path.is_file():
        ref = np.load(ref_path)["lum"]
        print(f"reference: cached {ref_path.name}", flush=True)
    else:
        ctl.close()
        t = time.perf_counter()
        job = pipeline.BakeJob(bpy.context, to_settings(props, resolution=res,
                                                        photons=int(reference * 1e6),
                                                        target_noise=0.01),
                               objects=objects)
        job.write_files = False
        job.run()
        ref = _lum(job.groups[0].rgba)
        np.savez_compressed(ref_path, lum=ref)
        print(f"reference: {reference:g} M photons, noise ~{job.report.noise:.1%} (estimated), "
              f"{time.perf_counter() - t:.0f} s", flush=True)
        ctl = preview.Controller(bpy.context, settings, objects, use_server=False)
    rows = []
    shots = {1.0: None, 5.0: None, 20.0: None}

    def on_frame(frame):
        t = time.perf_counter() - ctl.started
        rows.append((t, frame.photons, frame.noise, frame.target, _error(frame.rgba[0], ref, mask),
                     frame.radius_median, frame.level, frame.denoised, frame.gather_seconds))
        for at in shots:
            if shots[at] is None and t >= at - 0.25:
                shots[at] = (t, frame.rgba[0].copy())

    ctl.session.run_for(seconds - (ctl.engine_started - ctl.started), on_frame)
    ctl.close()
    print("preview (headless loop, from pressing it): t s, photons, noise estimate, target, "
          "error vs reference, median radius, gather level (halvings of the resolution), "
          "denoised (D), refresh seconds")
    for t, p, n, tg, e, r, lv, d, g in rows:
        print(f"  {t:6.2f}  {p / 1e6:6.2f} M  {(n or 0):6.1%}  {tg:6.1%}  {e:6.2%}  {r:.0f}  {lv}"
              f"  {'D' if d else '-'}  {g:.2f}")
    live = [r for r in rows[:-1]]  # the last: the final gather after the workers stopped
    if len(live) > 1:
        print(f"refreshes per second after the first: "
              f"{(len(live) - 1) / (live[-1][0] - live[0][0]):.2f} ({len(live)} refreshes; "
              f"median refresh {np.median([r[8] for r in live]):.2f} s, denoised ones "
              f"{np.median([r[8] for r in live if r[7]] or [0]):.2f} s)", flush=True)
    budgets = sorted({5.0, 10.0, float(seconds)})
    for at in budgets:  # what the viewport shows then: the newest picture by that time
        shown = [r for r in rows if r[0] <= at]
        if shown:
            t, p, _, _, e = shown[-1][:5]
            print(f"shown at {at:g} s: error {e:.2%} (the picture of {t:.2f} s, "
                  f"{p / 1e6:.2f} M photons)", flush=True)
    for budget, denoiser in [(b, d) for d in ("AUTO", "NONE") for b in budgets]:
        # photons: the cap of a TIME bake; raised so the budget decides. The default
        # denoiser (AUTO: OIDN on the raw photon map past 2.5 photons per texel), and
        # none, as the preview's refreshes.
        job = pipeline.BakeJob(bpy.context, to_settings(props, resolution=res, bake_until="TIME",
                                                        time_budget=budget, photons=100_000_000,
                                                        denoiser=denoiser),
                               objects=objects)
        job.write_files = False
        t = time.perf_counter()
        job.run()
        print(f"bake TIME {budget:g} s, denoiser {denoiser}: {time.perf_counter() - t:.1f} s, "
              f"{job.report.photons / 1e6:.2f} M photons, noise ~{job.report.noise:.1%}, "
              f"error vs reference {_error(job.groups[0].rgba, ref, mask):.2%}", flush=True)
    if pictures:
        out = pathlib.Path(pictures)
        out.mkdir(parents=True, exist_ok=True)
        for at, shot in shots.items():
            if shot is not None:
                _png(bpy, shot[1], out / f"preview_{int(at)}s.png")
                print(f"picture at {shot[0]:.1f} s -> {out / f'preview_{int(at)}s.png'}")


def main(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, nargs="*", default=[256, 512, 1024])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--error", type=float, default=20.0)
    ap.add_argument("--skip-error", action="store_true")
    ap.add_argument("--pictures", default=None)
    ap.add_argument("--view", type=float, default=0.0,
                    help="seconds of the Specular View timing (0: not run)")
    ap.add_argument("--reference", type=float, default=10.0,
                    help="million photons of the reference bake (--error; cached by count)")
    ap.add_argument("--cache", default=None,
                    help="folder of the reference bake (default benchmarks/cache, shared by "
                         "every worktree: a reference made by other code is keyed alike)")
    args = ap.parse_args(argv)
    bpy = _load()
    import os
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}", flush=True)
    for res in args.ticks:
        ui_path(bpy, res, args.seconds, edit=res == args.ticks[0])
    if not args.skip_error:
        error_vs_time(bpy, args.error, args.pictures, args.cache, args.reference)
    if args.view > 0:
        view_path(bpy, args.view)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
