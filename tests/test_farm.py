"""One bake split over farm tasks (issue 13): the exact chunk sums (engine/photon_sums.py),
trace_chunks against trace, and the batch sub-commands farm-prepare / farm-trace /
farm-merge run as a farm runs them, one process per task (``python batch.py -b FILE
--command photon_gather ...``), against a plain ``bake``. Every equality is exact: the
farm's promise is the same lightmap bit for bit, so there is no tolerance to justify."""
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from photon_gather.engine import lights as L
from photon_gather.engine import photon_sums as ps
from photon_gather.engine import photon_tracing as pt
from support.meshes import icosphere
from support.trace_scenes import make_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]
BLEND = ROOT / "demo" / "cornell_box.blend"
# 200,000 photons are 4 chunks of 65,536: 1, 2 and 3 parts all split them differently.
PHOTONS, RESOLUTION = "200000", "64"
EXR = "PhotonGather_Scene.exr"


# ------------------------------------------------------------------ exact sums, no Blender
def test_words_add_up_the_same_in_any_grouping():
    rng = np.random.default_rng(3)
    values = rng.random((50, 1000)) * rng.choice([1e-9, 1.0, 1e3], size=(50, 1000))
    e = ps.unit_exponent(values.sum(axis=0).max())
    words = [ps.to_words(v, e) for v in values]
    forward = [sum(w[i] for w in words) for i in (0, 1)]
    order = rng.permutation(50)
    grouped = [sum(words[j][i] for j in order[:17]) + sum(words[j][i] for j in order[17:])
               for i in (0, 1)]
    a, b = ps.from_words(*forward, e), ps.from_words(*grouped, e)
    assert np.array_equal(a, b)
    # What the words hold is the float64 sum up to 2^-96 of the unit per value added
    # (the rounding of each lo word), far below float64's own rounding of the sum.
    exact = values.sum(axis=0)
    assert np.abs(a - exact).max() <= np.abs(exact).max() * 1e-14


def test_maps_convert_every_block_of_texels():
    """PhotonSums.maps converts in blocks of MAP_ROWS texels: on an image whose texel
    count is no multiple of it (3.4 blocks), every value is that of the whole arrays'
    conversion, exactly (the conversion is elementwise: no tolerance)."""
    w, h = 190, 590
    assert (w * h) % ps.MAP_ROWS
    sums = ps.PhotonSums([(w, h)], 8, 3, 5)
    rng = np.random.default_rng(5)
    sums.hi[0] = rng.integers(0, 1 << 40, (w * h, ps.VALUES))
    sums.lo[0] = rng.integers(0, 1 << 50, (w * h, ps.VALUES))
    flux, flux_a, flux_sq = (m[0] for m in sums.maps())
    whole = ps.from_words(sums.hi[0][:, :6], sums.lo[0][:, :6], 3)
    assert np.array_equal(flux.reshape(-1, 3), whole[:, ps.FLUX])
    assert np.array_equal(flux_a.reshape(-1, 3), whole[:, ps.FLUX_A].astype(np.float32))
    assert np.array_equal(flux_sq.ravel(), ps.from_words(sums.hi[0][:, 6], sums.lo[0][:, 6], 5))
    assert flux.shape == (h, w, 3) and flux_a.dtype == np.float32


@pytest.fixture(scope="module")
def sphere_scene():
    verts, faces = icosphere(3)
    return make_scene(verts, faces[:, ::-1].copy(), 0.6)


def test_chunk_ranges_add_up_to_the_whole_trace(sphere_scene, monkeypatch):
    monkeypatch.setattr(pt, "CHUNK", 1 << 12)  # 30k photons: 8 chunks
    light = [L.Light("P", "POINT", (40.0, 30.0, 20.0))]
    args = (sphere_scene, light, [], 30_000, 6, 11, False)
    whole = pt.trace(*args)
    plan = pt.plan(sphere_scene, light, [], 30_000, 6)
    assert plan.n_chunks == 8
    for ranges in ([(0, 8)], [(0, 3), (3, 8)], [(5, 8), (0, 1), (1, 5)]):
        sums = None
        for first, last in ranges:
            part = pt.trace_chunks(*args, chunks=range(first, last))
            assert part.chunks == [(first, last)]
            sums = part if sums is None else (sums.add(part) or sums)
        merged = pt.finish(sums, plan, 0.0)
        for name in ("flux", "flux_a", "flux_sq"):
            for got, want in zip(getattr(merged, name), getattr(whole, name)):
                assert np.array_equal(got, want), (ranges, name)
        assert np.array_equal(merged.deposited_by_bounce, whole.deposited_by_bounce)
        assert np.array_equal(merged.reflected_by_bounce, whole.reflected_by_bounce)
        assert (merged.rays_cast, merged.deposits) == (whole.rays_cast, whole.deposits)
    assert whole.flux[0].sum() > 0


def test_sparse_sums_are_the_dense_maps_at_the_touched_texels(sphere_scene, monkeypatch):
    """The live preview's rounds keep only the texels their photons touched
    (``trace(sparse=True)``): over several chunks (merged by texel) every touched texel's
    flux, half A and squared sum are the dense maps' values bit for bit (the same integer
    words), and every texel left out is zero in the dense maps. Then a preview slot that
    adds the sparse round holds exactly what it holds after the dense one."""
    from photon_gather.engine import preview_loop as pl
    monkeypatch.setattr(pt, "CHUNK", 1 << 12)  # 30k photons: 8 chunks
    light = [L.Light("P", "POINT", (40.0, 30.0, 20.0))]
    args = (sphere_scene, light, [], 30_000, 6, 11, False)
    dense, sparse = pt.trace(*args), pt.trace(*args, sparse=True)
    assert sparse.flux is None and dense.touched is None
    for k, (texels, flux, flux_a, flux_sq) in enumerate(sparse.touched):
        assert texels.size and np.all(np.diff(texels) > 0)
        f, fa, sq = (m.reshape(m.shape[0] * m.shape[1], -1)
                     for m in (dense.flux[k], dense.flux_a[k], dense.flux_sq[k]))
        assert np.array_equal(flux, f[texels]) and np.array_equal(flux_a, fa[texels])
        assert np.array_equal(flux_sq, sq[texels, 0])
        rest = np.ones(f.shape[0], bool)
        rest[texels] = False
        assert not f[rest].any() and not sq[rest].any()
    assert np.array_equal(sparse.deposited_by_bounce, dense.deposited_by_bounce)
    slots = [pl.Slot(sphere_scene.image_sizes) for _ in range(2)]
    try:
        for slot, result in zip(slots, (dense, sparse)):
            slot.add(result)
            slot.add(result)
        for key in slots[0].arrays:
            assert np.array_equal(slots[0].arrays[key], slots[1].arrays[key]), key
    finally:
        for slot in slots:
            slot.close()


def test_partial_file_round_trip(sphere_scene, tmp_path, monkeypatch):
    monkeypatch.setattr(pt, "CHUNK", 1 << 12)
    light = [L.Light("P", "POINT", (40.0, 30.0, 20.0))]
    sums = pt.trace_chunks(sphere_scene, light, [], 10_000, 4, 1, False, chunks=range(1, 3))
    np.savez(tmp_path / "p.npz", **sums.to_arrays())
    again = ps.PhotonSums.from_arrays(dict(np.load(tmp_path / "p.npz")))
    for a, b in zip(sums.maps(), again.maps()):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert again.chunks == [(1, 3)] and again.rays == sums.rays > 0


# ------------------------------------------------------------------ the batch sub-commands
def run_batch(*argv, blend=BLEND):
    """One task, as a worker runs it: a fresh process, Blender's command line shape."""
    return subprocess.run(
        [sys.executable, str(ROOT / "batch.py"), "-b", str(blend), "--command",
         "photon_gather", *argv], capture_output=True, text=True, timeout=600)


def ok(*argv):
    out = run_batch(*argv)
    assert out.returncode == 0, out.stderr
    return out


def error_line(out):
    assert out.returncode == 1, (out.stdout, out.stderr)
    lines = [line for line in out.stderr.splitlines() if line.startswith("photon_gather")]
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    return lines[0]


@pytest.fixture(scope="module")
def plain_bake(tmp_path_factory):
    out = tmp_path_factory.mktemp("plain")
    ok("bake", "--photons", PHOTONS, "--resolution", RESOLUTION, "--output", str(out))
    return out


def farm_bake(out, traces):
    """prepare, the tracing tasks (each a list of farm-trace arguments), merge."""
    common = ("--output", str(out))
    ok("farm-prepare", "--photons", PHOTONS, "--resolution", RESOLUTION, *common)
    for extra in traces:
        ok("farm-trace", *extra, *common, "--processes", "1")
    return run_batch("farm-merge", *common)


@pytest.mark.parametrize("traces", [
    [["--part", "1", "--parts", "1"]],
    [["--part", "1", "--parts", "2"], ["--part", "2", "--parts", "2"]],
    # Three tasks, the last run first, one of them given by chunk range (4 chunks:
    # parts 1 and 2 of 3 hold chunks 0-1 and 2, so 3:4 is the rest).
    [["--chunks", "3:4"], ["--part", "2", "--parts", "3"], ["--part", "1", "--parts", "3"]],
], ids=["1-part", "2-parts", "3-parts"])
def test_merged_farm_bake_equals_the_plain_bake(plain_bake, tmp_path, traces):
    out = farm_bake(tmp_path, traces)
    assert out.returncode == 0, out.stderr
    farm = tmp_path / "photon_gather_farm"
    assert len([p for p in farm.glob("*.npz") if p.name != "layout.npz"]) == len(traces)
    want = (plain_bake / EXR).read_bytes()
    assert (tmp_path / EXR).read_bytes() == want  # the EXR file, byte for byte
    assert (tmp_path / "cornell_box_baked.blend").is_file()
    # The summary line reports the same bake (photons, radii, noise), all but seconds.
    summary = [line for line in out.stdout.splitlines() if line.startswith("photon_gather: Baked")]
    assert len(summary) == 1 and "0.20 M photons" in summary[0] and "noise ~" in summary[0]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """A prepared bake with its two parts traced, copied fresh for each error test."""
    out = tmp_path_factory.mktemp("prepared")
    ok("farm-prepare", "--photons", PHOTONS, "--resolution", RESOLUTION, "--output", str(out))
    for part in ("1", "2"):
        ok("farm-trace", "--part", part, "--parts", "2", "--output", str(out),
           "--processes", "1")
    return out


def fresh(prepared, tmp_path):
    shutil.copytree(prepared / "photon_gather_farm", tmp_path / "photon_gather_farm")
    return tmp_path / "photon_gather_farm"


def test_a_missing_part_is_one_line(prepared, tmp_path):
    farm = fresh(prepared, tmp_path)
    (farm / "part-0002-of-0002.npz").unlink()
    line = error_line(run_batch("farm-merge", "--output", str(tmp_path)))
    assert "Chunks 2..3 of 4 are missing" in line
    assert not (tmp_path / EXR).exists()


def test_a_duplicate_part_is_one_line(prepared, tmp_path):
    farm = fresh(prepared, tmp_path)
    shutil.copy(farm / "part-0002-of-0002.npz", farm / "chunks-000002-000004.npz")
    line = error_line(run_batch("farm-merge", "--output", str(tmp_path)))
    assert "Chunks 2..3 are in two partial files" in line


def test_a_part_of_another_prepare_is_one_line(prepared, tmp_path):
    farm = fresh(prepared, tmp_path)
    other = tmp_path / "other"
    ok("farm-prepare", "--photons", PHOTONS, "--resolution", RESOLUTION, "--output", str(other))
    shutil.copy(farm / "part-0001-of-0002.npz", other / "photon_gather_farm")
    ok("farm-trace", "--part", "2", "--parts", "2", "--output", str(other), "--processes", "1")
    line = error_line(run_batch("farm-merge", "--output", str(other)))
    assert "'part-0001-of-0002.npz' was traced for another prepared bake" in line


def test_bad_task_lines_are_one_line(tmp_path):
    line = error_line(run_batch("farm-merge", "--output", str(tmp_path)))
    assert "No farm layout" in line and "farm-prepare" in line
    out = run_batch("farm-prepare", "--photons", PHOTONS)
    assert out.returncode == 2 and "needs --output" in out.stderr


def test_a_part_out_of_range_is_one_line(prepared, tmp_path):
    fresh(prepared, tmp_path)
    line = error_line(run_batch("farm-trace", "--part", "3", "--parts", "2", "--output",
                                str(tmp_path)))
    assert "--part is 3; it must be between 1 and --parts (2)" in line
    line = error_line(run_batch("farm-trace", "--chunks", "2:9", "--output", str(tmp_path)))
    assert "outside the bake's 4 chunks" in line


def test_a_blend_edited_since_the_prepare_is_refused(prepared, tmp_path):
    fresh(prepared, tmp_path)
    edited = tmp_path / "edited.blend"
    script = ("import bpy; bpy.ops.wm.open_mainfile(filepath=%r); "
              "ob = next(o for o in bpy.data.objects if o.type == 'MESH'); "
              "ob.location.x += 0.01; bpy.ops.wm.save_as_mainfile(filepath=%r)"
              % (str(BLEND), str(edited)))
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True,
                   timeout=300)
    line = error_line(run_batch("farm-trace", "--part", "1", "--parts", "2", "--output",
                                str(tmp_path), blend=edited))
    assert "not the one the farm bake was prepared from" in line


def _edited_blend(tmp_path, name, edit):
    """A copy of the demo file with the Python statements ``edit`` run on it."""
    path = tmp_path / f"{name}.blend"
    script = ("import bpy; bpy.ops.wm.open_mainfile(filepath=%r); " % str(BLEND) + edit +
              "; bpy.ops.wm.save_as_mainfile(filepath=%r)" % str(path))
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True,
                   timeout=300)
    return path


def _plain_and_farm(tmp_path, blend, parts=("1", "2")):
    """The plain bake of ``blend`` and its farm bake in two tasks run in the order
    ``parts``: (the plain bake's stdout, the plain folder, the farm folder)."""
    plain = tmp_path / "plain"
    out = run_batch("bake", "--photons", PHOTONS, "--resolution", RESOLUTION, "--output",
                    str(plain), blend=blend)
    assert out.returncode == 0, out.stderr
    farm = tmp_path / "farm"
    common = ("--output", str(farm))
    assert run_batch("farm-prepare", "--photons", PHOTONS, "--resolution", RESOLUTION,
                     *common, blend=blend).returncode == 0
    for part in parts:
        traced = run_batch("farm-trace", "--part", part, "--parts", "2", *common,
                           "--processes", "1", blend=blend)
        assert traced.returncode == 0, traced.stderr
    merged = run_batch("farm-merge", *common, blend=blend)
    assert merged.returncode == 0, merged.stderr
    return out.stdout, plain, farm


def test_a_daylit_farm_bake_equals_the_plain_bake(tmp_path):
    """The World's light (traced as photons through the box's open side, with its
    daylight pilot) split over two tasks."""
    daylit = _edited_blend(tmp_path, "daylit", (
        "w = bpy.data.worlds.new('Sky'); bpy.context.scene.world = w; "
        "w.use_nodes = True; bg = w.node_tree.nodes['Background']; "
        "bg.inputs['Color'].default_value = (0.6, 0.7, 1.0, 1.0); "
        "bg.inputs['Strength'].default_value = 2.0"))
    stdout, plain, farm = _plain_and_farm(tmp_path, daylit, parts=("2", "1"))
    assert "daylight photons reach a baked surface" in stdout, stdout
    assert (farm / EXR).read_bytes() == (plain / EXR).read_bytes()


def test_a_farm_bake_through_modifiers_equals_the_plain_bake(tmp_path):
    """A box with a Subdivision Surface modifier (UV source Generate: the layout is
    packed on its base mesh and carried through the modifier): the merge stores the
    base mesh's layer from the prepared layout, and its EXR is the plain bake's."""
    rounded = _edited_blend(tmp_path, "rounded", (
        "m = bpy.data.objects['TallBox'].modifiers.new('Subdivision', 'SUBSURF'); "
        "m.levels = m.render_levels = 2"))
    _, plain, farm = _plain_and_farm(tmp_path, rounded)
    assert (farm / EXR).read_bytes() == (plain / EXR).read_bytes()
    # The saved file holds the layer on the base mesh: one UV per base loop (24 for
    # the box's 6 quads), inside [0, 1].
    check = ("import bpy, numpy as np; bpy.ops.wm.open_mainfile(filepath=%r); "
             "me = bpy.data.objects['TallBox'].data; l = me.uv_layers['PhotonLightmap']; "
             "uv = np.empty(len(me.loops) * 2, np.float32); l.uv.foreach_get('vector', uv); "
             "print('LAYER', len(me.loops), float(uv.min()), float(uv.max()))"
             % str(farm / "rounded_baked.blend"))
    shown = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True,
                           timeout=300)
    line = [x for x in shown.stdout.splitlines() if x.startswith("LAYER")]
    assert line, shown.stderr
    _, loops, lo, hi = line[0].split()
    assert int(loops) == 24 and 0.0 <= float(lo) < float(hi) <= 1.0


def test_farm_prepare_refuses_view(tmp_path):
    """The partial files carry photon sums, not direction reservoirs: a VIEW bake is
    refused at prepare with the one-line reason, and nothing is written."""
    from photon_gather.engine import farm
    from photon_gather.engine.errors import BakeError
    from photon_gather.engine.settings import BakeSettings

    with pytest.raises(BakeError, match="farm bake gathers 'DIFFUSE' only"):
        farm.save_layout(str(tmp_path / "f"), None, BakeSettings(specular="VIEW"), [], 1, "x")
    assert not (tmp_path / "f").exists()
