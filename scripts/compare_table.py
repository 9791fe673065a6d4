#!/usr/bin/env python3
"""The result table of a comparison directory (runs/compare-film): one row per run and
phrasing set, success per single-stage family and composite subtasks, from the committed
`dynamind-train eval` files, plus mean ± sd over seeds for runs named `NAME-sSEED`.

    scripts/compare_table.py runs/compare-film

Files read per run directory: eval.json (training phrasings), eval-held-out.json, and where the
composite family was evaluated on its own, eval-composite.json / eval-composite-held-out.json.
"""
import json
import statistics
import sys
from pathlib import Path

SINGLE = ["reach", "pick_place_bin", "pick_place_zone", "push"]


def families(run: Path, stem: str) -> dict:
    out = {}
    for name in (f"{stem}.json", f"{stem.replace('eval', 'eval-composite')}.json"):
        p = run / name
        if p.is_file():
            for f in json.loads(p.read_text())["families"]:
                out.setdefault(f["family"], f)
    return out


def cell(f: dict | None) -> str:
    return "–" if f is None else f"{round(100 * f['success_rate'])} %"


def composite(f: dict | None) -> str:
    if f is None:
        return "–"
    return f"{round(100 * f['success_rate'])} % ({f['subtasks_done']}/{f['subtasks_total']})"


def main(root: Path) -> None:
    runs = sorted(p for p in root.iterdir() if (p / "config.json").is_file())
    print("| run | phrasings | " + " | ".join(SINGLE) + " | composite (subtasks) |")
    print("|---" * (len(SINGLE) + 3) + "|")
    groups: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        for stem, label in (("eval", "training"), ("eval-held-out", "held-out")):
            fam = families(run, stem)
            if not fam:
                continue
            row = [cell(fam.get(f)) for f in SINGLE] + [composite(fam.get("composite"))]
            print(f"| {run.name} | {label} | " + " | ".join(row) + " |")
            if "-s" in run.name:
                groups.setdefault((run.name.rsplit("-s", 1)[0], label), []).append(fam)
    multi = {k: v for k, v in groups.items() if len(v) > 1}
    if multi:
        print()
        print("| model, seeds | phrasings | " + " | ".join(SINGLE) + " |")
        print("|---" * (len(SINGLE) + 2) + "|")
        for (name, label), fams in sorted(multi.items()):
            cells = []
            for f in SINGLE:
                rates = [100 * x[f]["success_rate"] for x in fams if f in x]
                sd = statistics.stdev(rates) if len(rates) > 1 else 0.0
                cells.append(f"{statistics.mean(rates):.0f} ± {sd:.0f}")
            print(f"| {name} ×{len(fams)} | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/compare-film"))
