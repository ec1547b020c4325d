"""The farm's speed-up on one machine: a bake split into N farm-trace tasks run as N
parallel local processes (one tracing process each, as N single-core workers would) against
the same bake traced by one task, with the prepare and merge overhead.

    .venv/bin/python benchmarks/farm_speedup.py [--photons 4000000] [--resolution 256]
        [--workers 2] [--out benchmarks/results/farm_speedup.json]

Each task is a fresh ``python batch.py -b FILE --command photon_gather ...`` process, as a
Worker runs it (so every task pays for loading bpy and the file). Both merged lightmaps
must be the same bytes; the script says so or fails."""
import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
BLEND = ROOT / "demo" / "cornell_box.blend"


def task(*argv):
    return [sys.executable, str(ROOT / "batch.py"), "-b", str(BLEND), "--command",
            "photon_gather", *argv]


CPU = {}


def timed(commands, name):
    """Run the commands in parallel; seconds until the last ends. CPU[name]: the CPU
    seconds (user + system) of each process (the machine is shared: wall time counts
    the other users' load too, CPU time does not)."""
    start = time.perf_counter()
    procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=tempfile.TemporaryFile())
             for c in commands]
    cpu = []
    for p, c in zip(procs, commands):
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        cpu.append(round(usage.ru_utime + usage.ru_stime, 2))
        if p.returncode:
            p.stderr.seek(0)
            raise SystemExit(f"{' '.join(c)} failed: {p.stderr.read().decode()}")
    CPU[name] = cpu
    return time.perf_counter() - start


def farm(out, photons, resolution, parts):
    common = ("--output", str(out))
    prepare = timed([task("farm-prepare", "--photons", str(photons), "--resolution",
                          str(resolution), *common)], "prepare")
    trace = timed([task("farm-trace", "--part", str(i), "--parts", str(parts), *common,
                        "--processes", "1") for i in range(1, parts + 1)], "trace")
    merge = timed([task("farm-merge", *common)], "merge")
    return {"prepare_s": round(prepare, 2), "trace_s": round(trace, 2),
            "merge_s": round(merge, 2), "total_s": round(prepare + trace + merge, 2),
            "cpu_s": dict(CPU)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--photons", type=int, default=4_000_000)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "farm_speedup.json"))
    args = ap.parse_args()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        one = farm(pathlib.Path(tmp) / "one", args.photons, args.resolution, 1)
        many = farm(pathlib.Path(tmp) / "many", args.photons, args.resolution, args.workers)
        exr = "PhotonGather_Scene.exr"
        same = (pathlib.Path(tmp) / "one" / exr).read_bytes() == \
            (pathlib.Path(tmp) / "many" / exr).read_bytes()
    result = {"scene": "demo/cornell_box.blend", "photons": args.photons,
              "resolution": args.resolution, "cores": os.cpu_count(),
              "load_average_before": [round(v, 2) for v in load_before],
              "load_average_after": [round(v, 2) for v in os.getloadavg()],
              "one_task": one, f"{args.workers}_tasks": many,
              "trace_speedup": round(one["trace_s"] / many["trace_s"], 2),
              "total_speedup": round(one["total_s"] / many["total_s"], 2),
              "overhead_share": round((many["prepare_s"] + many["merge_s"]) / many["total_s"], 3),
              "same_lightmap": same}
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    if not same:
        raise SystemExit("the merged lightmaps differ")


if __name__ == "__main__":
    main()
