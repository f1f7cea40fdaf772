"""Two ``equigspr evaluate --out`` files side by side: is the behaviour the same? (a table)

Per (profile, method): RE, TE, RR and F1 before / after, and the median time per pair;
then, over the cases both files hold, the cases whose success changed and the largest
per-case change of RE and TE. Run both evaluations with the same arguments (``--motions``,
``--seed``) on two checkouts, e.g. before and after a refactoring:

    .venv/bin/python benchmarks/compare_evaluations.py before.json after.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    args = ap.parse_args()
    before, after = (json.loads(p.read_text()) for p in (args.before, args.after))
    old = {(s["profile"], s["method"]): s for s in before["summary"] if "method" in s}
    print("| profile | method | RE (deg) | TE (cm) | RR (%) | F1 (%) | time p50 (ms) |")
    print("|---|---|---|---|---|---|---|")
    for s in after["summary"]:
        o = old.get((s["profile"], s["method"]))
        if o is None:
            continue
        print(
            f"| {s['profile']} | {s['method']} | {o['RE_deg']:.2f} / {s['RE_deg']:.2f} | {o['TE_cm']:.1f} / "
            f"{s['TE_cm']:.1f} | {100 * o['RR']:.1f} / {100 * s['RR']:.1f} | {100 * o['F1']:.1f} / "
            f"{100 * s['F1']:.1f} | {o['time_ms']:.0f} / {s['time_ms']:.0f} |"
        )
    rows = {(r["case"], r["method"]): r for r in before["rows"]}
    changed, d_re, d_te, n = [], 0.0, 0.0, 0
    for r in after["rows"]:
        o = rows.get((r["case"], r["method"]))
        if o is None:
            continue
        n += 1
        if o["success"] != r["success"]:
            changed.append(f"{r['case']} {r['method']}: {o['success']} -> {r['success']}")
        if all(math.isfinite(x) for x in (o["re_deg"], r["re_deg"], o["te_m"], r["te_m"])):
            d_re = max(d_re, abs(o["re_deg"] - r["re_deg"]))
            d_te = max(d_te, abs(o["te_m"] - r["te_m"]))
    print(
        f"\n{n} (case, method) rows in both; success changed in {len(changed)}"
        + (": " + "; ".join(changed) if changed else "")
        + f"; largest per-case change: RE {d_re:.3g} deg, TE {100 * d_te:.3g} cm."
    )


if __name__ == "__main__":
    main()
