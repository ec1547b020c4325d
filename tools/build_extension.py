"""Build the installable Photon Gather extension zips (``make extension``).

    .venv/bin/python tools/build_extension.py [--platform linux-x64 ...] [--no-all]
                                              [--wheels-dir DIR] [--dist-dir DIR] [--offline]

1. Downloads the wheels that ``blender_manifest.toml`` lists (``wheels = [...]``) with
   ``pip download``: the file names are the pins, so pip is asked for exactly that name,
   version, Python (cp311) and platform, and any other file is an error. numpy is never
   bundled (Blender ships it); a wheel already in the wheels folder is not downloaded again.
2. Stages a copy of the package whose manifest lists only the platforms being built and
   their wheels, and builds it with Blender's own extension tool: ``blender --command
   extension build --split-platforms`` where a Blender executable is found ($BLENDER or
   ``blender`` on PATH), otherwise the same ``blender_ext.py`` that the PyPI ``bpy`` module
   ships. One zip per platform (``photon_gather-VERSION-linux_x64.zip`` ...) and, when all
   platforms are built, ``photon_gather-VERSION.zip`` for all of them.
3. Validates the staged manifest and every zip with the same tool (``extension validate``),
   checks each zip holds exactly its platform's wheels and none of the development tree,
   and fails on any warning or error.

What goes into a zip is decided by the manifest's ``[build] paths_exclude_pattern``.
Exit status 0 on success, 1 with the reason otherwise.
"""
import argparse
import importlib.util
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
MANIFEST = "blender_manifest.toml"
PYTHON_VERSION = "3.11"  # the Python of Blender 4.2 to 5.0
PYTHON_TAG = "cp311"

# Never copied into the staging folder: large, or outputs of this very build. Top-level
# names only, except Python caches; the manifest's exclude patterns decide the rest.
STAGE_IGNORE_TOP = {".git", ".venv", ".pytest_cache", ".gl", ".whl", "wheels", "dist",
                    "build", "out", "benchmarks"}


def _stage_ignore(directory, names):
    top = pathlib.Path(directory).resolve() == ROOT
    return {n for n in names if n == "__pycache__" or n.endswith((".pyc", ".zip"))
            or (top and n in STAGE_IGNORE_TOP)}


# Paths that must never be inside a zip (the manifest's exclude patterns should keep them
# out; this is the check that they did).
FORBIDDEN_TOP = {"tests", "benchmarks", "demo", "docs", "tools", ".ci", ".venv", ".git", "out",
                 "dist", "build", "Makefile", "requirements.txt", "batch.py", ".gitignore"}


class BuildError(Exception):
    pass


# --------------------------------------------------------------------------- manifest


def read_manifest(path):
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def parse_wheel(filename):
    """(distribution, version, python tag, abi tag, [platform tags]) of a wheel file name."""
    parts = pathlib.PurePosixPath(filename).name[:-len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise BuildError(f"not a wheel file name: {filename}")
    name, version = parts[0], parts[1]
    python, abi, platforms = parts[-3], parts[-2], parts[-1].split(".")
    return name, version, python, abi, platforms


def wheels_by_platform(manifest, blender_ext):
    """{platform: [wheel path as in the manifest]} for every platform the manifest declares."""
    platforms = manifest.get("platforms") or []
    wheels = manifest.get("wheels") or []
    if not platforms:
        raise BuildError(f"{MANIFEST} declares no 'platforms'")
    result = {p: [] for p in platforms}
    for wheel in wheels:
        name, _, python, abi, _ = parse_wheel(wheel)
        if name.lower() == "numpy":
            raise BuildError("numpy is Blender's own and must not be bundled: " + wheel)
        # CPython 3.11 builds, or a py3-none wheel that only carries a platform's
        # shared libraries (pyoidn: Open Image Denoise, loaded through ctypes).
        if not ((python == PYTHON_TAG and abi in (PYTHON_TAG, "abi3", "none"))
                or (python == "py3" and abi == "none")):
            raise BuildError(f"{wheel} is not a wheel for CPython {PYTHON_VERSION}")
        targets = [p for p in platforms if blender_ext.
                   blender_platform_compatible_with_wheel_platform_from_filepath(p, wheel)]
        if not targets:
            raise BuildError(f"{wheel} is for none of the platforms {platforms}")
        for p in targets:
            result[p].append(wheel)
    for p, listed in result.items():
        if not listed:
            raise BuildError(f"no wheel is listed for platform {p}")
    return result


def _toml_list(key, values):
    body = "".join(f'  "{v}",\n' for v in values)
    return f"{key} = [\n{body}]"


def staged_manifest_text(text, platforms, wheels):
    """The manifest text with its top-level ``platforms`` and ``wheels`` lists replaced."""
    for key, values in (("platforms", platforms), ("wheels", wheels)):
        pattern = re.compile(rf"^{key}\s*=\s*\[.*?\]", re.MULTILINE | re.DOTALL)
        text, count = pattern.subn(lambda _m: _toml_list(key, values), text, count=1)
        if count != 1:
            raise BuildError(f"{MANIFEST} has no top-level '{key} = [...]' list")
    parsed = tomllib.loads(text)
    assert parsed["platforms"] == list(platforms) and parsed["wheels"] == list(wheels)
    return text


# --------------------------------------------------------------------------- wheels


def download_wheels(wheels, wheels_dir, offline=False):
    """Make every listed wheel exist in wheels_dir, asking pip for exactly that file."""
    wheels_dir.mkdir(parents=True, exist_ok=True)
    groups = {}  # one pip call per platform-tag set
    for wheel in wheels:
        filename = pathlib.PurePosixPath(wheel).name
        if (wheels_dir / filename).is_file():
            continue
        name, version, python, abi, platform_tags = parse_wheel(filename)
        groups.setdefault((tuple(platform_tags), abi), []).append((name, version, filename))
    if offline and groups:
        missing = ", ".join(f for items in groups.values() for _, _, f in items)
        raise BuildError(f"--offline and not in {wheels_dir}: {missing}")
    for (platform_tags, abi), items in groups.items():
        cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
               "--python-version", PYTHON_VERSION, "--implementation", "cp", "--abi", abi,
               "--dest", str(wheels_dir), "--progress-bar", "off", "--quiet"]
        for tag in platform_tags:
            cmd += ["--platform", tag]
        cmd += [f"{name}=={version}" for name, version, _ in items]
        print("pip download", " ".join(f"{n}=={v}" for n, v, _ in items),
              "for", ".".join(platform_tags), flush=True)
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            raise BuildError("pip download failed:\n" + (run.stderr or run.stdout).strip())
        for _, _, filename in items:
            if not (wheels_dir / filename).is_file():
                got = sorted(p.name for p in wheels_dir.glob("*.whl"))
                raise BuildError(f"pip did not fetch the pinned file {filename} "
                                 f"(the folder has: {', '.join(got)})")


# --------------------------------------------------------------------------- Blender's tool


def find_blender_ext():
    """(command prefix, blender_ext module) for Blender's extension tool.

    A Blender executable ($BLENDER, or ``blender`` on PATH) runs ``--command extension``;
    without one, the ``blender_ext.py`` of the installed ``bpy`` module is run with this
    Python and given Blender's own list of valid tags, exactly as Blender does. The module
    is loaded here too (it imports only the standard library) for its platform rules."""
    spec = importlib.util.find_spec("bpy")
    ext_py = tags_py = None
    if spec is not None and spec.submodule_search_locations:
        base = pathlib.Path(list(spec.submodule_search_locations)[0])
        found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if found:
            ext_py = found[-1]
            tags_py = ext_py.parents[3] / "modules/_bpy_internal/extensions/tags.py"
    blender = os.environ.get("BLENDER") or shutil.which("blender")
    if blender:
        prefix = [blender, "--background", "--factory-startup", "--command", "extension"]
    elif ext_py is not None:
        prefix = [sys.executable, str(ext_py)]
    else:
        raise BuildError("neither a Blender executable ($BLENDER or 'blender' on PATH) nor "
                         "the bpy module is available; run with the venv's Python "
                         "(make extension)")
    if ext_py is None:  # a Blender executable but no bpy module: ask Blender for the file
        out = subprocess.run(
            [blender, "--background", "--factory-startup", "--python-expr",
             "import bpy, os; print('BLENDER_EXT=' + os.path.join(bpy.utils.system_resource("
             "'SCRIPTS'), 'addons_core', 'bl_pkg', 'cli', 'blender_ext.py'))"],
            capture_output=True, text=True)
        match = re.search(r"^BLENDER_EXT=(.+)$", out.stdout, re.MULTILINE)
        if not match:
            raise BuildError("could not locate blender_ext.py in " + blender)
        ext_py = pathlib.Path(match.group(1).strip())
        tags_py = ext_py.parents[3] / "modules/_bpy_internal/extensions/tags.py"
    module_spec = importlib.util.spec_from_file_location("_photon_gather_blender_ext", ext_py)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    extra = [] if blender else ["--valid-tags", str(tags_py)]
    return prefix, extra, module, ("blender --command extension" if blender else str(ext_py))


def run_tool(prefix, args, extra_for):
    """Run one extension-tool command with JSON output; fail on a warning or an error."""
    cmd = prefix + [args[0]] + args[1:] + ["--output-type", "JSON"] + extra_for
    run = subprocess.run(cmd, capture_output=True, text=True)
    messages, problems = [], []
    for line in run.stdout.splitlines():
        line = line.strip()
        if not line.startswith("["):
            continue  # Blender's own banner lines
        try:
            kind, text = json.loads(line)
        except ValueError:
            continue
        messages.append((kind, text))
        if kind in ("WARN", "ERROR", "FATAL_ERROR"):
            problems.append(f"{kind}: {text}")
    if run.returncode != 0 and not problems:
        problems.append(f"exit status {run.returncode}: {(run.stderr or run.stdout).strip()}")
    # Directory validation reports manifest errors as STATUS lines and a non-zero status.
    if run.returncode != 0:
        problems += [f"{k}: {t}" for k, t in messages if k == "STATUS"]
    if problems:
        raise BuildError(f"{' '.join(args[:1])} failed:\n  " + "\n  ".join(problems))
    return [text for kind, text in messages if kind == "STATUS"]


# --------------------------------------------------------------------------- checks


def check_zip(path, expected_wheels):
    """The zip holds its platform's wheels and none of the development tree."""
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
    wheels = sorted(n for n in names if n.endswith(".whl"))
    expected = sorted(w[2:] if w.startswith("./") else w for w in expected_wheels)
    if wheels != expected:
        raise BuildError(f"{path.name}: wheels {wheels}, expected {expected}")
    bad = sorted({n for n in names if n.split("/")[0] in FORBIDDEN_TOP
                  or "__pycache__/" in n or n.endswith(".pyc")})
    if bad:
        raise BuildError(f"{path.name} holds development files: {', '.join(bad[:10])}")
    if "__init__.py" not in names or MANIFEST not in names:
        raise BuildError(f"{path.name} lacks __init__.py or {MANIFEST}")
    if any(pathlib.PurePosixPath(n).name.startswith("numpy-") for n in wheels):
        raise BuildError(f"{path.name} bundles numpy")


# --------------------------------------------------------------------------- build


def build(platforms=None, build_all=True, wheels_dir=None, dist_dir=None, offline=False):
    """Build the zips; returns [(path, size in bytes)]."""
    wheels_dir = pathlib.Path(wheels_dir or ROOT / "wheels").resolve()
    dist_dir = pathlib.Path(dist_dir or ROOT / "dist").resolve()
    prefix, extra, blender_ext, tool_name = find_blender_ext()
    manifest_text = (ROOT / MANIFEST).read_text()
    manifest = tomllib.loads(manifest_text)
    per_platform = wheels_by_platform(manifest, blender_ext)
    declared = list(per_platform)
    platforms = list(platforms or declared)
    unknown = [p for p in platforms if p not in per_platform]
    if unknown:
        raise BuildError(f"unknown platform(s) {unknown}; the manifest declares {declared}")
    build_all = build_all and set(platforms) == set(declared)
    wheels = [w for w in manifest["wheels"] if any(w in per_platform[p] for p in platforms)]

    download_wheels(wheels, wheels_dir, offline=offline)
    print(f"extension tool: {tool_name}", flush=True)

    dist_dir.mkdir(parents=True, exist_ok=True)
    version = manifest["version"]
    built = []
    with tempfile.TemporaryDirectory(prefix="photon_gather_stage_") as tmp:
        stage = pathlib.Path(tmp) / manifest["id"]
        shutil.copytree(ROOT, stage, ignore=_stage_ignore)
        (stage / "wheels").mkdir()
        for wheel in wheels:
            shutil.copy2(wheels_dir / pathlib.PurePosixPath(wheel).name, stage / "wheels")
        (stage / MANIFEST).write_text(staged_manifest_text(manifest_text, platforms, wheels))

        for line in run_tool(prefix, ["validate", str(stage)], extra):
            print("validate:", line)
        out_dir = pathlib.Path(tmp) / "out"
        out_dir.mkdir()
        run_tool(prefix, ["build", "--source-dir", str(stage), "--output-dir", str(out_dir),
                          "--split-platforms"], extra)
        targets = [(f"{manifest['id']}-{version}-{p.replace('-', '_')}.zip", per_platform[p])
                   for p in platforms]
        if build_all:
            run_tool(prefix, ["build", "--source-dir", str(stage), "--output-dir",
                              str(out_dir)], extra)
            targets.append((f"{manifest['id']}-{version}.zip", wheels))
        for name, expected in targets:
            path = out_dir / name
            if not path.is_file():
                raise BuildError(f"the build did not write {name}")
            for line in run_tool(prefix, ["validate", str(path)], extra):
                print(f"validate {name}:", line)
            check_zip(path, expected)
            final = dist_dir / name
            shutil.move(str(path), final)
            built.append((final, final.stat().st_size))
    return built


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--platform", action="append", dest="platforms",
                        help="build only this platform (repeatable; default: all the "
                             "manifest declares, plus the all-platform zip)")
    parser.add_argument("--no-all", action="store_true", help="skip the all-platform zip")
    parser.add_argument("--wheels-dir", help="where wheels are downloaded (default wheels/)")
    parser.add_argument("--dist-dir", help="where the zips are written (default dist/)")
    parser.add_argument("--offline", action="store_true",
                        help="use only wheels already in the wheels folder")
    args = parser.parse_args(argv)
    try:
        built = build(args.platforms, not args.no_all, args.wheels_dir, args.dist_dir,
                      args.offline)
    except BuildError as exc:
        print(f"build_extension: error: {exc}", file=sys.stderr)
        return 1
    for path, size in built:
        print(f"built {path} ({size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
