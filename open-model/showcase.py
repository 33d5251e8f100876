#!/usr/bin/env python3
"""Before/after grid of the open default on photos it was not trained on: for each photo the
crop, the mesh render, the unedited neural re-render, then edits (mouth open, eyes closed,
smile, neutral) — all through the `smirk` CLI (reconstruct, then edit with --set).

    python open-model/showcase.py --smirk PATH/TO/smirk --out open-model/results/edits.png \
        ../shared/data/london:smiling_front_014 ../shared/data/utkface:29_1_4_2017...

Each argument is FOLDER:NAME-PREFIX (the folder has landmarks.npz and images/). Needs numpy
and pillow. `--smile` is the expression direction recorded by build_face_model.py
(build_info.json: smile_direction).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
from PIL import Image, ImageDraw


def run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{r.stderr}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("photos", nargs="+")
    ap.add_argument("--smirk", required=True)
    ap.add_argument("--bundle")
    ap.add_argument("--build-info", help="build_info.json of the face model (smile direction)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--tile", type=int, default=160)
    args = ap.parse_args()
    smile = None
    if args.build_info:
        smile = np.array(json.load(open(args.build_info))["smile_direction"], dtype=np.float64)
    bundle = ["--bundle", args.bundle] if args.bundle else []
    cols = ["photo crop", "mesh", "re-render", "mouth open", "eyes closed", "smile", "neutral"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, spec in enumerate(args.photos):
            folder, prefix = spec.rsplit(":", 1)
            d = np.load(os.path.join(folder, "landmarks.npz"))
            names = [str(n) for n in d["names"]]
            i = next((j for j, n in enumerate(names) if n.startswith(prefix)), None)
            if i is None:
                sys.exit(f"{spec}: no photo named {prefix}* in {folder}")
            img = os.path.join(folder, "images", names[i])
            lm = os.path.join(tmp, f"{k}.npy")
            np.save(lm, d["landmarks"][i].astype(np.float32))
            out = os.path.join(tmp, str(k))
            run([args.smirk, "reconstruct", *bundle, "--image", img, "--landmarks", lm, "--out", out])
            params = json.load(open(os.path.join(out, "params.json")))
            p = params["params"] if "params" in params else params
            exp = np.array(p["expression"], dtype=np.float64)
            edits = {
                "mouth open": "jaw.0=0.35",
                "eyes closed": "eyelid=1",
                "smile": ",".join(f"expression.{j}={v:.4f}" for j, v in enumerate(exp + (smile if smile is not None else 0) * 1.0))
                if smile is not None else f"expression.0={exp[0] + 3:.4f}",
                "neutral": "expression=0,jaw=0,eyelid=0",
            }
            tiles = [Image.open(os.path.join(out, "crop.png")), Image.open(os.path.join(out, "render.png")),
                     Image.open(os.path.join(out, "synth.png"))]
            for name, s in edits.items():
                e = os.path.join(tmp, f"{k}-{name.replace(' ', '_')}.png")
                run([args.smirk, "edit", *bundle, "--image", img, "--params", os.path.join(out, "params.json"),
                     "--set", s, "--out", e])
                tiles.append(Image.open(e))
            rows.append([t.convert("RGB").resize((args.tile, args.tile), Image.BICUBIC) for t in tiles])
    t, head = args.tile, 22
    grid = Image.new("RGB", (t * len(cols), head + t * len(rows)), "white")
    draw = ImageDraw.Draw(grid)
    for c, name in enumerate(cols):
        draw.text((c * t + 6, 5), name, fill="black")
    for r, row in enumerate(rows):
        for c, tile in enumerate(row):
            grid.paste(tile, (c * t, head + r * t))
    grid.save(args.out)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
