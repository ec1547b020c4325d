"""Turn the stability suite's JSON lines (recorded by tests/support/stability_record.py)
into the README's markdown table.

    python tools/stability_table.py [JSONL] [-o OUT.md] [--readme README.md]

With --readme the table replaces what stands between the README's markers
``<!-- stability-table:start -->`` and ``<!-- stability-table:end -->`` (`make
stability-table` runs the suite and does this).

JSONL defaults to $PHOTON_GATHER_STABILITY_TABLE or build/stability.jsonl. The newest row
of each (family, case) is kept; rows are grouped by family in the suite's order.
"""
import argparse
import json
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
ORDER = ("scale", "brightness", "accumulation", "geometry", "density", "materials",
         "lights", "gather", "thin_walls", "faults")


def load(path):
    rows = {}
    for line in pathlib.Path(path).read_text(encoding="utf-8").splitlines():
        if line.strip():
            row = json.loads(line)
            key = (row["family"], row["case"])
            if key not in rows or row["time"] >= rows[key]["time"]:
                rows[key] = row
    rank = {f: i for i, f in enumerate(ORDER)}
    return sorted(rows.values(), key=lambda r: (rank.get(r["family"], len(ORDER)), r["family"],
                                                r["time"]))


def _cell(text):
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(rows):
    out = ["| family | case | what is checked | tolerance | result |",
           "| --- | --- | --- | --- | --- |"]
    for r in rows:
        result = ("pass: " if r["passed"] else "FAIL: ") + r["result"]
        if r.get("see"):
            result += f" (also {r['see']})"
        out.append("| " + " | ".join(_cell(c) for c in (
            r["family"].replace("_", " "), r["case"], r["checked"], r["tolerance"], result)) + " |")
    failed = sum(not r["passed"] for r in rows)
    out.append("")
    out.append(f"{len(rows)} cases, {len(rows) - failed} pass, {failed} fail.")
    return "\n".join(out) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("jsonl", nargs="?", default=os.environ.get(
        "PHOTON_GATHER_STABILITY_TABLE") or str(ROOT / "build" / "stability.jsonl"))
    parser.add_argument("-o", "--output", help="write the markdown here (default: stdout)")
    parser.add_argument("--readme", help="replace the table between the markers of this file")
    args = parser.parse_args(argv)
    text = markdown(load(args.jsonl))
    if args.readme:
        readme = pathlib.Path(args.readme)
        body = readme.read_text(encoding="utf-8")
        start, end = "<!-- stability-table:start -->", "<!-- stability-table:end -->"
        if start not in body or end not in body:
            print(f"{readme}: markers {start} / {end} not found", file=sys.stderr)
            return 1
        head, rest = body.split(start, 1)
        _, tail = rest.split(end, 1)
        readme.write_text(head + start + "\n" + text.rstrip("\n") + "\n" + end + tail,
                          encoding="utf-8")
    elif args.output:
        pathlib.Path(args.output).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
