#!/usr/bin/env python3
"""How far a rank correlation with a MediaPipe blendshape score can go on a set of photos, and
where a model's ranking loses, from one `smirk evaluate --csv` file. numpy only.

MediaPipe's `jawOpen` is near 0 on a closed mouth, and there its order is the blendshape
network's noise: no reconstruction can rank those photos against it. For each threshold this
prints the Spearman correlation of a model that ranks every photo at or above the threshold
exactly and those below it at random (mean of many draws) — a ceiling for the set — and, for
the model in the file, the Spearman within the lower and upper halves of the score and the
area under the ROC curve for picking out the most open fifth and tenth.

    python open-model/score_ceiling.py results.csv [--model mouth_opening] [--score jawOpen]
"""
import argparse
import csv

import numpy as np


def ranks(a):
    order = np.argsort(a, kind="stable")
    r = np.empty(len(a))
    r[order] = np.arange(len(a))
    return r


def spearman(a, b):
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def auc(score, positive):
    r = ranks(score) + 1
    n1 = int(positive.sum())
    n0 = len(positive) - n1
    return float((r[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("csv")
    ap.add_argument("--model", action="append",
                    help="model columns (default: mouth_opening, jaw_opening, jaw_param)")
    ap.add_argument("--score", default="jawOpen", help="MediaPipe score column")
    ap.add_argument("--thresholds", default="0.005,0.01,0.02")
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with open(args.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{args.csv}: no rows")
    for col in [args.score] + (args.model or []):
        if col not in rows[0]:
            raise SystemExit(f"{args.csv}: no column {col!r} (columns: {', '.join(rows[0])})")
    score = np.array([float(r[args.score]) for r in rows])
    models = args.model or ["mouth_opening", "jaw_opening", "jaw_param"]
    rng = np.random.default_rng(args.seed)
    q = np.quantile(score, [0.1, 0.25, 0.5, 0.75, 0.9])
    print(f"{args.csv}: {len(rows)} photos; {args.score} at 10/25/50/75/90%: "
          + " / ".join(f"{v:.3f}" for v in q))
    print("ceiling (photos under the threshold ranked at random, the rest exactly):")
    for thr in (float(t) for t in args.thresholds.split(",")):
        low = score < thr
        draws = []
        for _ in range(args.draws):
            s = score.copy()
            s[low] = rng.uniform(0.0, thr, int(low.sum()))
            draws.append(spearman(s, score))
        print(f"  {args.score} < {thr:g} ({100 * low.mean():.0f}% of photos): "
              f"Spearman {np.mean(draws):.3f}")
    lower = score < np.median(score)
    for m in models:
        v = np.array([float(r[m]) for r in rows])
        print(f"{m}: Spearman {spearman(v, score):.3f}; within the lower half "
              f"{spearman(v[lower], score[lower]):.3f}, upper half "
              f"{spearman(v[~lower], score[~lower]):.3f}; ROC AUC for the top fifth "
              f"{auc(v, score > np.quantile(score, 0.8)):.3f}, tenth "
              f"{auc(v, score > np.quantile(score, 0.9)):.3f}")


if __name__ == "__main__":
    main()
