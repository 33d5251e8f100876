#!/usr/bin/env python3
"""Loss curves of a smirk-trainer run (losses.jsonl) as one PNG, with pillow only: each named
loss in its own panel, raw values faint and a 25-iteration moving average on top, and the
first/last averages printed in the panel title.

    python open-model/plot_losses.py runs/x/losses.jsonl --keys landmark_loss_mp,cycle_loss --out curves.png
"""
import argparse
import json

from PIL import Image, ImageDraw


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", help="losses.jsonl files (stages, in order)")
    ap.add_argument("--keys", required=True, help="comma-separated loss names")
    ap.add_argument("--out", required=True)
    ap.add_argument("--window", type=int, default=25)
    args = ap.parse_args()
    keys = args.keys.split(",")
    rows = []
    for path in args.logs:
        stage = path.split("/")[-2] if "/" in path else path
        for line in open(path):
            r = json.loads(line)
            if "iteration" in r:
                r["_stage"] = stage
                rows.append(r)
    W, H, pad = 520, 190, 34
    img = Image.new("RGB", (W, H * len(keys)), "white")
    d = ImageDraw.Draw(img)
    for k, key in enumerate(keys):
        ys = [r[key] for r in rows if key in r]
        y0 = k * H
        if not ys:
            d.text((pad, y0 + 8), f"{key}: not logged", fill="black")
            continue
        n = args.window
        avg = [sum(ys[max(0, i - n + 1):i + 1]) / len(ys[max(0, i - n + 1):i + 1]) for i in range(len(ys))]
        lo, hi = min(ys), max(ys)
        hi = min(hi, sorted(ys)[int(0.98 * (len(ys) - 1))] * 1.2)  # clip rare spikes
        span = (hi - lo) or 1.0
        sx = lambda i: pad + (W - 2 * pad) * i / max(1, len(ys) - 1)
        sy = lambda v: y0 + H - pad + 8 - (H - 2 * pad) * (min(v, hi) - lo) / span
        d.rectangle([pad, y0 + pad - 8, W - pad, y0 + H - pad + 8], outline=(180, 180, 180))
        d.line([(sx(i), sy(v)) for i, v in enumerate(ys)], fill=(190, 205, 235), width=1)
        d.line([(sx(i), sy(v)) for i, v in enumerate(avg)], fill=(20, 60, 160), width=2)
        first = sum(ys[:n]) / len(ys[:n])
        d.text((pad, y0 + 6), f"{key}: mean of first {n} {first:.4g} -> last {n} {avg[-1]:.4g} ({len(ys)} iterations)", fill="black")
        d.text((4, y0 + pad - 8), f"{hi:.3g}", fill=(90, 90, 90))
        d.text((4, y0 + H - pad), f"{lo:.3g}", fill=(90, 90, 90))
    img.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
