#!/usr/bin/env python3
"""Two models on the same photos, paired: from two `smirk evaluate --csv` files (rows matched by
photo name), each headline number for A and B and the difference B - A with a 95% paired
bootstrap interval (the same resampled photos for both models, so the photos' shared
difficulty cancels). A difference whose interval leaves out 0 is marked `*`. numpy only.

    python open-model/compare.py old.csv new.csv [--resamples 2000] [--seed 0]
"""
import argparse
import csv

import numpy as np

# (label, model column, MediaPipe score column or None for a mean)
METRICS = [
    ("NME", "nme", None),
    ("mouth vs jawOpen", "mouth_opening", "jawOpen"),
    ("jaw vs jawOpen", "jaw_opening", "jawOpen"),
    ("jaw parameter vs jawOpen", "jaw_param", "jawOpen"),
    ("eyelid L vs eyeBlinkLeft", "eyelid_left", "eyeBlinkLeft"),
    ("eyelid R vs eyeBlinkRight", "eyelid_right", "eyeBlinkRight"),
    ("mesh closure L vs eyeBlinkLeft", "eye_closure_left", "eyeBlinkLeft"),
    ("mesh closure R vs eyeBlinkRight", "eye_closure_right", "eyeBlinkRight"),
    ("re-render L1", "l1_face", None),
]


def read(path):
    with open(path, newline="") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def ranks(x):
    """Average ranks along the last axis (ties share their mean rank), as smirk evaluate."""
    order = np.argsort(x, axis=-1, kind="stable")
    r = np.empty_like(x)
    np.put_along_axis(r, order, np.arange(x.shape[-1], dtype=float), axis=-1)
    # ties: average the ranks of equal values, row by row
    for row_x, row_r in zip(x.reshape(-1, x.shape[-1]), r.reshape(-1, x.shape[-1])):
        vals, inv = np.unique(row_x, return_inverse=True)
        if len(vals) < len(row_x):
            row_r[:] = (np.bincount(inv, row_r) / np.bincount(inv))[inv]
    return r


def spearman(a, b):
    """Row-wise Spearman correlation of 2-D arrays (NaN where a side is constant)."""
    ra, rb = ranks(a), ranks(b)
    ra -= ra.mean(-1, keepdims=True)
    rb -= rb.mean(-1, keepdims=True)
    den = np.sqrt((ra**2).sum(-1) * (rb**2).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (ra * rb).sum(-1) / den


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="smirk evaluate --csv of model A (the baseline)")
    ap.add_argument("b", help="smirk evaluate --csv of model B")
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    a, b = read(args.a), read(args.b)
    names = sorted(set(a) & set(b))
    if len(names) < 3:
        raise SystemExit(f"only {len(names)} photo(s) in both {args.a} and {args.b}: nothing to compare")

    def draws(m):
        # the same seed for every metric: the same resampled photos wherever none is left out
        return np.random.default_rng(args.seed).integers(0, m, size=(args.resamples, m))

    print(f"{len(names)} photos in both ({len(a)} in A, {len(b)} in B); {args.resamples} paired resamples")
    print(f"{'':32} {'A':>8} {'B':>8} {'B - A':>8}  95% interval of B - A")
    for label, col, score in METRICS:
        cols = [col] + ([score] if score else [])
        if any(c not in a[names[0]] or c not in b[names[0]] for c in cols):
            continue

        def values(rows, c):
            return np.array([float(rows[n][c]) for n in names])

        xa, xb = values(a, col), values(b, col)
        if score is None:
            ok = np.isfinite(xa) & np.isfinite(xb)
            xa, xb, d = xa[ok], xb[ok], draws(ok.sum())
            va, vb = xa.mean(), xb.mean()
            diffs = xb[d].mean(-1) - xa[d].mean(-1)
        else:
            s = values(a, score)
            ok = np.isfinite(xa) & np.isfinite(xb) & np.isfinite(s)
            xa, xb, s = xa[ok], xb[ok], s[ok]
            d = draws(ok.sum())
            va, vb = spearman(xa[None], s[None])[0], spearman(xb[None], s[None])[0]
            diffs = spearman(xb[d], s[d]) - spearman(xa[d], s[d])
        diffs = diffs[np.isfinite(diffs)]
        lo, hi = np.percentile(diffs, [2.5, 97.5])
        mark = "*" if lo > 0 or hi < 0 else ""
        print(f"{label:32} {va:8.4f} {vb:8.4f} {vb - va:+8.4f}  [{lo:+.4f}, {hi:+.4f}] {mark}")


if __name__ == "__main__":
    main()
