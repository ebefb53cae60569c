"""Per-item A/B of two `dig eval synthetic` folders: mean IoU, centred body MVE, CD and IR of
each variant on the items both folders hold, their means, and on how many items B beats A.

    .venv/bin/python benchmarks/compare_eval.py A_DIR B_DIR [--variants ours,ours_gt_body]

The folders must come from the same ``--n`` / ``--seed`` (same items, same perturbed starts);
``--set`` overrides (see each folder's settings.json) are what is being compared. Run-to-run
noise of one fit is ±0.01–0.05 IoU (drjit's scatter-add order), so read the means and the win
counts, not single items.

The last line per variant keeps, item by item, the fit (A's or B's) with the lower final total
loss (``report.json`` ``final_losses``) and gives its mean centred MVE: what choosing between the
two settings per image by the loss alone would reach (figures: ``docs/results.md``).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

METRICS = (("mean IoU", lambda r: statistics.mean(r["iou"].values()) if r.get("iou") else None, +1),
           ("centred MVE mm", lambda r: r.get("mve_centred_mm"), -1),
           ("CD 1e-4", lambda r: r.get("cd_1e4"), -1),
           ("IR %", lambda r: r.get("ir"), -1))


def load_items(folder: Path) -> dict[str, dict]:
    items = folder / "items"
    if not items.is_dir():
        raise SystemExit(f"{folder}: not a `dig eval synthetic` folder (no items/)")
    out = {}
    for d in sorted(items.iterdir()):
        f = d / "results.json"
        if f.is_file():
            out[d.name] = json.loads(f.read_text())
    return out


def final_loss(folder: Path, item: str, variant: str) -> float | None:
    f = folder / "items" / item / f"fit_{variant}" / "report.json"
    if not f.is_file():
        return None
    return json.loads(f.read_text()).get("final_losses", {}).get("total")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--variants", default="ours,ours_gt_body")
    args = ap.parse_args()
    a, b = load_items(Path(args.a)), load_items(Path(args.b))
    for variant in [v for v in args.variants.split(",") if v]:
        common = [k for k in a if k in b and variant in a[k] and variant in b[k]]
        if not common:
            print(f"{variant}: no item fitted in both folders")
            continue
        print(f"\n## {variant}: {len(common)} items, A = {args.a}, B = {args.b}\n")
        print("| item | " + " | ".join(f"{m} A | B" for m, _, _ in METRICS) + " |")
        print("|---|" + "---|---|" * len(METRICS))
        cols = {m: ([], []) for m, _, _ in METRICS}
        for k in common:
            cells = []
            for m, get, _ in METRICS:
                va, vb = get(a[k][variant]), get(b[k][variant])
                cells += ["–" if va is None else f"{va:.3f}", "–" if vb is None else f"{vb:.3f}"]
                if va is not None and vb is not None:
                    cols[m][0].append(va)
                    cols[m][1].append(vb)
            print(f"| {k} | " + " | ".join(cells) + " |")
        for garment in ("upper", "lower", None):
            keys = [k for k in common if garment is None or a[k]["garment"] == garment]
            if not keys:
                continue
            cells = []
            for m, get, sign in METRICS:
                pairs = [(get(a[k][variant]), get(b[k][variant])) for k in keys]
                pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
                if not pairs:
                    cells.append(f"{m}: –")
                    continue
                ma, mb = statistics.mean(x for x, _ in pairs), statistics.mean(y for _, y in pairs)
                wins = sum(1 for x, y in pairs if sign * (y - x) > 0)
                cells.append(f"{m} {ma:.3f} → {mb:.3f} (B better on {wins}/{len(pairs)})")
            print(f"- {garment or 'all'} ({len(keys)}): " + "; ".join(cells))
        picked = []
        for k in common:
            la, lb = final_loss(Path(args.a), k, variant), final_loss(Path(args.b), k, variant)
            ma, mb = a[k][variant].get("mve_centred_mm"), b[k][variant].get("mve_centred_mm")
            if None not in (la, lb, ma, mb):
                picked.append(ma if la <= lb else mb)
        if picked:
            print(f"- lower final loss kept per item ({len(picked)}): centred MVE mm {statistics.mean(picked):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
