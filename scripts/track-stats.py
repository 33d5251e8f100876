#!/usr/bin/env python3
"""The table of docs/tracking.md: `smirk track` on the sample clips, smoothed and raw, with and
without the re-render, on one thread; prints jitter, still-window variance, lag and speed
from each run's track.json.

    python3 scripts/track-stats.py [--smirk BIN] [--shared DIR] [--out DIR] [CLIP ...]

The clips are evaluation only: nothing here feeds back into the filter's defaults.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main():
    target = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/smirk-rs/target"))
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--smirk", default=str(target / "release/smirk"))
    p.add_argument("--shared", default=os.environ.get("SMIRK_SHARED", str(ROOT.parent / "shared")))
    p.add_argument("--out", default="/tmp/smirk-track-stats")
    p.add_argument("clips", nargs="*", default=["dafoe", "skarsgard"])
    a = p.parse_args()
    runs = [("on", []), ("off", []), ("on", ["--no-rerender"]), ("off", ["--no-rerender"])]
    rows = []
    for clip in a.clips:
        video = Path(a.shared) / "assets/smirk/samples" / f"{clip}.mp4"
        for smooth, extra in runs:
            out = Path(a.out) / f"{clip}-{smooth}{''.join(extra).replace('--', '-')}"
            cmd = [a.smirk, "--threads", "1", "track", "--video", str(video), "--out", str(out), "--smooth", smooth, *extra]
            print("$", " ".join(cmd), file=sys.stderr)
            subprocess.run(cmd, check=True)
            r = json.loads((out / "track.json").read_text())
            rows.append((clip, smooth, "no" if extra else "yes", r))
    print("| clip | smooth | re-render | frames/s | jitter (% face) | still lm std (% face) | still expr var | still jaw var (mrad²) | jaw lag (ms) | expr lag (ms) | filter (ms) | re-pose (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for clip, smooth, rerender, r in rows:
        s = r["stats"]["smoothed"]
        lag = r["stats"]["lag"] or {}
        ms = r["ms_per_frame"]
        def f(v, k=1.0, d=3):
            return "–" if v is None else f"{v * k:.{d}f}"
        print(
            f"| {clip} | {smooth} | {rerender} | {r['tracked_fps']:.1f} | {f(s['jitter'], 100, 2)} | "
            f"{f(s['still_landmark_std'], 100, 2)} | {f(s['still_expression_var'], 1, 4)} | {f(s['still_jaw_var'], 1e6, 1)} | "
            f"{f(lag.get('jaw_ms'), 1, 0)} | {f(lag.get('expression_ms'), 1, 0)} | {f(ms.get('smooth'), 1, 3)} | {f(ms.get('pose smoothed'), 1, 2)} |"
        )


if __name__ == "__main__":
    main()
