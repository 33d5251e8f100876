#!/usr/bin/env python3
"""What a model's mouth measures follow among MediaPipe's blendshape scores, from one
`smirk evaluate --csv` file and the blendshape `.npz` of the same photos
(`open-model/blendshapes.py`). numpy only.

`smirk evaluate` ranks the mouth against `jawOpen`, which scores the jaw's drop: a smile whose
lips part over the teeth with the jaw closed has `jawOpen` near 0 and a wide lip gap. This
prints the Spearman correlation of each model column with `jawOpen`, with the lips' own scores
(`mouthLowerDown`, `mouthUpperUp`: the mean of left and right), with their sum and with
`mouthSmile`; then how the model's rank in excess of `jawOpen`'s follows each score (where the
model opens what `jawOpen` calls closed), and the model's median among the photos `jawOpen`
calls closed (< 0.01), smiling or not.

    python open-model/mouth_scores.py results.csv blendshapes.npz [--model jaw_param ...]
"""
import argparse
import csv

import numpy as np

from compare import ranks, spearman  # average ranks, ties shared, as smirk evaluate


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("csv")
    ap.add_argument("npz")
    ap.add_argument("--model", action="append",
                    help="model columns (default: mouth_opening, jaw_opening, jaw_param)")
    args = ap.parse_args()
    try:
        with open(args.csv, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise SystemExit(f"{args.csv}: {e.strerror}")
    if not rows:
        raise SystemExit(f"{args.csv}: no rows")
    models = args.model or ["mouth_opening", "jaw_opening", "jaw_param"]
    for col in models:
        if col not in rows[0]:
            raise SystemExit(f"{args.csv}: no column {col!r} (columns: {', '.join(rows[0])})")
    try:
        z = np.load(args.npz)
    except (OSError, ValueError) as e:
        raise SystemExit(f"{args.npz}: not a blendshape .npz ({e})")
    for key in ("names", "categories", "scores"):
        if key not in z.files:
            raise SystemExit(f"{args.npz}: no array {key!r} (arrays: {', '.join(z.files)})")
    index = {str(n): i for i, n in enumerate(z["names"])}
    cats = [str(c) for c in z["categories"]]
    missing = [r["name"] for r in rows if r["name"] not in index]
    if missing:
        raise SystemExit(f"{args.npz}: no scores for {len(missing)} photo(s), e.g. {missing[0]}")
    scores = z["scores"][[index[r["name"]] for r in rows]]

    def score(name):
        cols = [c for c in (name, name + "Left", name + "Right") if c in cats]
        if not cols:
            raise SystemExit(f"{args.npz}: no category {name!r}")
        return scores[:, [cats.index(c) for c in cols]].mean(axis=1)

    named = {s: score(s) for s in ("jawOpen", "mouthLowerDown", "mouthUpperUp", "mouthSmile")}
    named["jawOpen + mouthLowerDown + mouthUpperUp"] = (
        named["jawOpen"] + named["mouthLowerDown"] + named["mouthUpperUp"])
    jaw_open = named["jawOpen"]
    closed = jaw_open < 0.01
    smiling = named["mouthSmile"] > 0.5
    print(f"{args.csv}: {len(rows)} photos, {int(closed.sum())} with jawOpen < 0.01 "
          f"({int((closed & smiling).sum())} of them with mouthSmile > 0.5)")
    for m in models:
        v = np.array([float(r[m]) for r in rows])
        corr = ", ".join(f"{s} {spearman(v, x):.3f}" for s, x in named.items())
        excess = ranks(v) - ranks(jaw_open)
        follows = ", ".join(f"{s} {np.corrcoef(excess, ranks(named[s]))[0, 1]:.3f}"
                            for s in ("mouthLowerDown", "mouthUpperUp", "mouthSmile"))
        med = lambda sel: float(np.median(v[sel])) if sel.any() else float("nan")
        print(f"{m}: Spearman with {corr}")
        print(f"  its rank over jawOpen's follows {follows}; median with jawOpen < 0.01: "
              f"smiling {med(closed & smiling):.4f}, not {med(closed & ~smiling):.4f}")


if __name__ == "__main__":
    main()
