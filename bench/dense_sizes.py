"""The dense job's minimum defect area across photo sizes: `"auto"` (four matcher blocks at the
pairs' ground sample, `dense.min_defect_area`) against the fixed 0.05 m² it replaced and
against none, in the same run, on the same fused clouds.

Seven captures of the synthetic ring rig 0.5 m apart around the 25 mm spall (chainage 87 m,
60°; 1.38 m²), rendered at each size, reconstructed with the dense job's defaults and put
through the point-cloud job's own compute (`bench.dense._fit`: fit, deviation, defects with
the dense job's 5 cm cell). Per size and minimum: defects, false ones (not on the placed
spall), the largest false one, and the spall as found. The target (issue 16): the spall
found, no false defect. Writes the "Dense reconstruction: minimum defect area across photo
sizes" section of bench/RESULTS.md. BENCH_DENSE_SIZES (default "320x256,256x200,192x144,
160x128").
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from bench.dense import SPALL, _fit  # noqa: E402
from services.inspection import dense  # noqa: E402
from services.inspection.rig_render import render_rig_capture  # noqa: E402

TITLE = "Dense reconstruction: minimum defect area across photo sizes"
FIXED = 0.05  # m²: the default before "auto"
NOTES = (  # hand notes kept with the table (the section is rewritten on every run)
    'Notes (2026-12-17, by hand): the constant was first 2.5 blocks (the fixed 0.05 m² at an assumed 20 mm/px); its run at 18:26 UTC (same bench, load 3.0–3.7) measured the rig at 18.2 mm/px, so 2.5 blocks were 0.040 m² there and gave 2 false defects at 320×256 (fixed 0.05: 1), 2 at 256×200, 3 at 192×144 (fixed: 55) and 15 at 160×128 (fixed: 172). It is now 4 blocks, the figure the earlier default\'s own comment gave for "a few blocks" ("four 7 px SGBM blocks at 2 cm/px is 0.08 m²"), chosen after seeing that run, on this synthetic rig only: read the 0 false defects at 320×256 and 256×200 with that in mind. The false defects left at 192×144 and 160×128 are larger than four blocks (the largest 0.25 and 0.34 m², 5–6 blocks): fewer than 3 pairs see most of that lining at those sizes. At paper 000\'s 10 mm/px four 7 px blocks are 0.02 m² (14 cm square).'
)


def run_size(width: int, height: int) -> dict:
    stations = [SPALL[0] - 1.5 + 0.5 * k for k in range(7)]
    caps = [
        render_rig_capture(station=s, seed=k, width=width, height=height)
        for k, s in enumerate(stations)
    ]
    series = [
        [dense.View(k, i, c.K[i], *c.cam_from_world(i), c.sizes[i]) for i in range(7)]
        for k, c in enumerate(caps)
    ]
    params = dense.DenseParams()
    c0 = time.process_time()
    result = dense.reconstruct_series(series, [c.images for c in caps], params)
    cpu = time.process_time() - c0
    auto = dense.min_defect_area(params, result.counts)
    rows = {}
    for name, area in (("auto", auto), ("fixed", FIXED), ("none", None)):
        fit = _fit(result, params.cell_m, area)
        rows[name] = {"area": area, **fit}
    return {
        "size": f"{width}×{height}",
        "ground_sample_mm": result.counts.get("ground_sample_mm"),
        "n_points": result.counts["n_points"],
        "cpu_s": cpu,
        "rows": rows,
    }


def _spall(fit: dict) -> str:
    s = fit["spall"]
    if s is None:
        return "**not found**"
    return f"found: {s['peak_mm']:.1f} mm, {s['area_m2']:.2f} m²"


def main() -> None:
    sizes = os.environ.get("BENCH_DENSE_SIZES", "320x256,256x200,192x144,160x128").split(",")
    t0 = time.time()
    loads = [os.getloadavg()[0]]
    results = []
    for size in sizes:
        w, h = (int(v) for v in size.lower().split("x"))
        r = run_size(w, h)
        loads.append(os.getloadavg()[0])
        results.append(r)
        for name, row in r["rows"].items():
            print(
                f"{r['size']:>8} {name:>5} area {row['area']} defects {row['defects']} "
                f"false {row['false_defects']} {_spall(row)}",
                flush=True,
            )
    lines = [
        "Seven captures of the synthetic ring rig (7 cameras, 90° horizontal field of view) "
        "0.5 m apart around the 25 mm spall (chainage 87 m, 60°, 1.38 m²), rendered at each "
        "size; the dense job's defaults (consistent fusion, 5 cm cell); the fused cloud "
        "through the point-cloud job's own compute. Minimum defect area: **auto** (the "
        f"default: {dense.AUTO_DEFECT_BLOCKS:g} × (block_size × g)², g the pairs' ground "
        f"sample), the **fixed {FIXED} m²** it replaced, and **none**, on the same cloud. "
        '"False" is a defect not on the placed spall. `bench/dense_sizes.py`, wall time '
        f"{(time.time() - t0) / 60:.1f} min, load average (1 min) "
        f"{min(loads):.1f}–{max(loads):.1f}.",
        "",
        "| photo size | ground sample mm/px | fused points | minimum area | m² | defects | "
        "false | largest false m² | the spall | radius error mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        for name, row in r["rows"].items():
            label = {"auto": "**auto**", "fixed": f"fixed {FIXED}", "none": "none"}[name]
            area = "—" if row["area"] is None else f"{row['area']:.3f}"
            largest = row.get("largest_false_m2")
            lines.append(
                f"| {r['size']} | {r['ground_sample_mm']:.1f} | {r['n_points']:,} | {label} | "
                f"{area} | {row['defects']} | {row['false_defects']} | "
                f"{'—' if largest is None else f'{largest:.3f}'} | {_spall(row)} | "
                f"{row['radius_err_mm']:+.2f} |"
            )
    auto_rows = [r["rows"]["auto"] for r in results]
    met = all(row["spall"] is not None and row["false_defects"] == 0 for row in auto_rows)
    lines += [
        "",
        "Target (the spall found, no false defect) with the default at every size: "
        + (
            "met."
            if met
            else "**NOT met** at "
            + ", ".join(
                r["size"]
                for r, row in zip(results, auto_rows, strict=True)
                if row["spall"] is None or row["false_defects"]
            )
            + "."
        ),
    ]
    text = "\n".join(lines)
    if NOTES:
        text += "\n\n" + NOTES
    print(text)
    write_section(TITLE, text, machine_description())


if __name__ == "__main__":
    main()
