"""One bake split over the tasks of a render farm (Flamenco: ``flamenco/photon_gather_bake.js``),
on the engine side: the layout file the prepare task writes once (atlas UVs, texel maps,
valid texels, settings, chunk count), the partial files the tracing tasks write (the
exact sums of a range of photon chunks, ``photon_sums.PhotonSums``), and the checks the
merge makes before it adds them up. Everything lives in one folder under the bake's
output folder (``FARM_FOLDER``), which the farm's workers share.

The merged trace equals the trace of one machine bit for bit: chunk k draws its photons
from SeedSequence(seed, spawn_key=(k,)) whichever task traces it, and chunk sums are
integer words, which add up to the same words in any grouping. Nothing here touches
Blender (``operators/farm.py`` is the adapter)."""
import dataclasses
import hashlib
import json
import os
import uuid

import numpy as np

from . import photon_sums
from .errors import BakeError

FARM_FOLDER = "photon_gather_farm"
LAYOUT_FILE = "layout.npz"
FORMAT = 1
_MAP_FIELDS = ("surface_id", "normal", "position", "area", "coverage")


def farm_folder(output_dir):
    return os.path.join(os.path.abspath(output_dir), FARM_FOLDER)


def chunk_ranges(n_chunks, parts):
    """``parts`` contiguous (first, last + 1) ranges that cover 0..n_chunks, as even as
    they can be (the first ones one chunk longer); a part may be empty when there are
    more parts than chunks."""
    parts = int(parts)
    if parts < 1:
        raise BakeError(f"--parts is {parts}; it must be at least 1")
    base, extra = divmod(int(n_chunks), parts)
    out, first = [], 0
    for i in range(parts):
        last = first + base + (1 if i < extra else 0)
        out.append((first, last))
        first = last
    return out


def part_range(n_chunks, part, parts):
    """Chunks of part ``part`` (1-based) of ``parts``."""
    if not 1 <= int(part) <= int(parts):
        raise BakeError(f"--part is {part}; it must be between 1 and --parts ({parts})")
    return chunk_ranges(n_chunks, parts)[int(part) - 1]


def _feed(h, value, depth=0):
    """Hash ``value``: arrays by their bytes, objects by their fields (a few levels)."""
    if isinstance(value, np.ndarray):
        h.update(np.ascontiguousarray(value).tobytes())
    elif isinstance(value, (list, tuple)) and depth < 4:
        for v in value:
            _feed(h, v, depth + 1)
    elif isinstance(value, dict) and depth < 4:
        for k in sorted(value, key=str):
            h.update(str(k).encode())
            _feed(h, value[k], depth + 1)
    elif hasattr(value, "__dict__") and not callable(value) and depth < 4:
        _feed(h, vars(value), depth + 1)
    else:
        text = "fn" if callable(value) else repr(value)
        # No memory addresses (they differ between processes).
        h.update((type(value).__name__ if " at 0x" in text else text).encode())


def scene_fingerprint(scene, lights, emitters, daylight=None):
    """A hash of what the photons see (meshes, materials, lights, the World's light): a
    tracing task whose .blend differs from the prepared one (edited since, another file)
    is refused."""
    h = hashlib.sha256()
    if daylight is not None:
        _feed(h, daylight)
    for r in scene.records:
        h.update(r.name.encode())
        for array in (r.positions, r.triangles, r.corner_normals, r.material):
            h.update(np.ascontiguousarray(array).tobytes())
    for m in scene.materials:
        h.update(repr((m.name, tuple(m.albedo), tuple(m.emission), m.texture_uv_map)).encode())
        if m.texture is not None:
            h.update(np.ascontiguousarray(m.texture).tobytes())
        for layer in (getattr(m, "coat", None), getattr(m, "reading", None),
                      getattr(m, "oren", None)):
            if layer is not None:
                h.update(np.ascontiguousarray(layer, dtype=np.float64).tobytes())
    for light in list(lights) + list(emitters):
        for name, value in sorted(vars(light).items()):
            h.update(name.encode())
            if isinstance(value, np.ndarray):
                h.update(np.ascontiguousarray(value).tobytes())
            else:
                h.update(repr(value).encode())
    return h.hexdigest()


def _atomic_savez(path, arrays):
    """Write ``path`` whole or not at all (a worker killed mid-write leaves no half file
    that the merge would take for a partial)."""
    tmp = f"{path}.{uuid.uuid4().hex}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


# ------------------------------------------------------------------------ the layout
def save_layout(folder, run, settings, objects, n_chunks, fingerprint):
    """The prepared bake: ``run``'s groups (names, UVs, chart ids, texel maps, valid
    texels) and what every task must agree on. Old partial files in ``folder`` are
    removed (they belong to an earlier prepare). Returns the layout's id."""
    if getattr(settings, "specular", "DIFFUSE") == "VIEW":
        # The tasks' partial files carry the photon sums, not the direction reservoirs.
        raise BakeError("A farm bake gathers 'DIFFUSE' only: set specular to DIFFUSE, or "
                        "bake the VIEW lightmap on one machine with 'bake'")
    if getattr(settings, "directional", "NONE") != "NONE":
        # Nor the direction sums of the directional lightmaps.
        raise BakeError("A farm bake writes no directional lightmaps: set directional to "
                        "NONE, or bake them on one machine with 'bake'")
    os.makedirs(folder, exist_ok=True)
    for name in os.listdir(folder):
        if name.endswith(".npz") and name != LAYOUT_FILE or name.endswith(".tmp"):
            os.remove(os.path.join(folder, name))
    layout_id = uuid.uuid4().hex
    meta = {"format": FORMAT, "layout_id": layout_id, "settings": dataclasses.asdict(settings),
            "objects": list(objects), "n_chunks": int(n_chunks), "fingerprint": fingerprint,
            "groups": [{"image_name": g.image_name, "records": [r.name for r in g.records]}
                       for g in run.groups]}
    arrays = {"meta": np.array(json.dumps(meta))}
    for gi, group in enumerate(run.groups):
        for ri, (uv, ids) in enumerate(zip(group.uvs, group.chart_ids)):
            arrays[f"g{gi}_uv{ri}"], arrays[f"g{gi}_ids{ri}"] = uv, ids
            if group.base_uvs and group.base_uvs[ri] is not None:
                arrays[f"g{gi}_base{ri}"] = group.base_uvs[ri]  # the layer the merge stores
        for name in _MAP_FIELDS:
            arrays[f"g{gi}_{name}"] = getattr(group.maps, name)
        arrays[f"g{gi}_valid"] = group.valid
        arrays[f"g{gi}_mapinfo"] = np.array(json.dumps({
            "method_used": group.maps.method_used, "warning": group.maps.warning,
            "supersample": group.maps.supersample}))
    _atomic_savez(os.path.join(folder, LAYOUT_FILE), arrays)
    return layout_id


def load_layout(folder):
    """The layout file's meta (a dict) and arrays; a clear error where it is missing."""
    path = os.path.join(folder, LAYOUT_FILE)
    if not os.path.isfile(path):
        raise BakeError(f"No farm layout at '{path}': run 'farm-prepare' with the same "
                        "--output first")
    try:
        data = dict(np.load(path, allow_pickle=False))
        meta = json.loads(str(data.pop("meta")))
    except Exception as exc:  # noqa: BLE001 - a damaged file is one line
        raise BakeError(f"The farm layout '{path}' cannot be read ({exc}); run "
                        "'farm-prepare' again") from exc
    if meta.get("format") != FORMAT:
        raise BakeError(f"The farm layout '{path}' was written by another version of Photon "
                        "Gather; run 'farm-prepare' again")
    return meta, data


def apply_layout(run, meta, arrays):
    """Give ``run`` (its scene read from the .blend) the prepared groups instead of
    building UVs and texel maps again."""
    from .bake_run import AtlasGroup
    from ..gpu_passes.texel_maps import TexelMaps

    by_name = {r.name: r for r in run.scene.bake_records}
    groups = []
    for gi, g in enumerate(meta["groups"]):
        missing = [n for n in g["records"] if n not in by_name]
        if missing:
            raise BakeError(f"Object '{missing[0]}' of the prepared bake is not in this file; "
                            "run 'farm-prepare' again on the file the tasks open")
        group = AtlasGroup(g["image_name"], [by_name[n] for n in g["records"]])
        for ri in range(len(group.records)):
            group.uvs.append(arrays[f"g{gi}_uv{ri}"])
            group.chart_ids.append(arrays[f"g{gi}_ids{ri}"])
        base = [arrays.get(f"g{gi}_base{ri}") for ri in range(len(group.records))]
        group.base_uvs = base if any(b is not None for b in base) else []
        info = json.loads(str(arrays[f"g{gi}_mapinfo"]))
        group.maps = TexelMaps(**{name: arrays[f"g{gi}_{name}"] for name in _MAP_FIELDS},
                               **info)
        group.valid = arrays[f"g{gi}_valid"]
        # normal maps: the bent normals from the layout (the merge scales the indirect
        # light by the uniform model: the tasks collect no photon directions)
        from . import normal_maps
        group.shading = normal_maps.group_shading(group, run.scene.materials,
                                                  group.maps.width)
        groups.append(group)
    run.groups = groups
    run.report.invalid_texels = int(sum(((g.maps.surface_id > 0) & ~g.valid).sum()
                                        for g in groups))


# ------------------------------------------------------------------------ partial files
def partial_name(first, last, part=None, parts=None):
    if part is not None:
        return f"part-{int(part):04d}-of-{int(parts):04d}.npz"
    return f"chunks-{int(first):06d}-{int(last):06d}.npz"


def save_partial(folder, name, sums, meta, first, last):
    arrays = sums.to_arrays()
    arrays["partial"] = np.array(json.dumps({
        "format": FORMAT, "layout_id": meta["layout_id"], "first": int(first),
        "last": int(last), "n_chunks": int(meta["n_chunks"])}))
    path = os.path.join(folder, name)
    _atomic_savez(path, arrays)
    return path


def load_partials(folder, meta):
    """All partial files of ``folder``, checked: each of this layout, together covering
    every chunk exactly once. Returns their sum (PhotonSums) and the file names. A
    missing, duplicate, damaged or mismatched part is one BakeError naming it."""
    n = int(meta["n_chunks"])
    names = sorted(f for f in os.listdir(folder) if f.endswith(".npz") and f != LAYOUT_FILE)
    parts = []
    for name in names:
        try:
            with np.load(os.path.join(folder, name), allow_pickle=False) as data:
                arrays = dict(data)
            info = json.loads(str(arrays.pop("partial")))
            sums = photon_sums.PhotonSums.from_arrays(arrays)
        except Exception as exc:  # noqa: BLE001
            raise BakeError(f"The partial file '{name}' in '{folder}' cannot be read ({exc}); "
                            "delete it and run its 'farm-trace' task again") from exc
        if info.get("layout_id") != meta["layout_id"]:
            raise BakeError(f"The partial file '{name}' was traced for another prepared bake "
                            f"(not the layout in '{folder}'); delete it and run its "
                            "'farm-trace' task again")
        expected = [(info["first"], info["last"])] if info["last"] > info["first"] else []
        if sums.chunks != expected:
            raise BakeError(f"The partial file '{name}' holds chunks {sums.chunks}, not the "
                            f"{info['first']}..{info['last'] - 1} it names; run its task again")
        parts.append((info["first"], info["last"], name, sums))
    parts.sort(key=lambda p: (p[0], p[1]))
    covered = 0
    owner = None
    total = None
    for first, last, name, sums in parts:
        if first == last:
            continue  # an empty part (more tasks than chunks)
        if first < covered:
            raise BakeError(f"Chunks {first}..{min(last, covered) - 1} are in two partial "
                            f"files, '{owner}' and '{name}'; delete the one that does not "
                            "belong to this job and merge again")
        if first > covered:
            raise BakeError(_missing(covered, first, n))
        covered, owner = last, name
        if total is None:
            total = sums
        else:
            total.add(sums)
    if covered < n:
        raise BakeError(_missing(covered, n, n))
    return total, [p[2] for p in parts]


def _missing(first, last, n):
    return (f"Chunks {first}..{last - 1} of {n} are missing (no partial file traced them); "
            "run the 'farm-trace' tasks that cover them, then merge again")
