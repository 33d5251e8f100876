#!/usr/bin/env python3
"""Check that both sides of the benchmark run the same network on the same weights:
  1. this repo's ONNX builder (make_models.py) against the fixture's torch export, on the
     fixture's generator weights (onnxruntime on both);
  2. onnxruntime on each generator_<tag>.onnx against `smirk eval translator` on smirk_<tag>.pt;
  3. onnxruntime on the fixture encoder ONNX against `smirk eval encoder` on smirk_random.pt.
Differences use the fixtures' rule: max |a - b| / max(1, max |b|). Exits 1 above `--tol`.

  check_agreement.py --smirk PATH/TO/smirk --reference ../shared/reference --dir out/bench"""

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort


def rel(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def run_ort(model, x):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
    names = [o.name for o in s.get_outputs()]
    return dict(zip(names, s.run(None, {s.get_inputs()[0].name: x})))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--smirk", required=True)
    ap.add_argument("--reference", default="../shared/reference")
    ap.add_argument("--dir", default="out/bench")
    ap.add_argument("--tol", type=float, default=1e-4)
    a = ap.parse_args()
    ref, d = Path(a.reference), Path(a.dir)
    rng = np.random.default_rng(1)
    worst = []

    x6 = rng.random((1, 6, 224, 224), dtype=np.float32)
    e = rel(run_ort(d / "generator_fixture.onnx", x6)["y"],
            run_ort(ref / "smirk_generator_random.onnx", x6)["y"])
    print(f"generator builder vs fixture torch export (onnxruntime both): {e:.2e}")
    worst.append(e)

    np.savez(d / "check_in6.npz", input=x6)
    for tag in ("fixture", "released"):
        subprocess.run([a.smirk, "eval", "translator", "--checkpoint", str(d / f"smirk_{tag}.pt"),
                        "--input", str(d / "check_in6.npz"), "--out", str(d / f"check_{tag}.npz")],
                       check=True)
        ours = np.load(d / f"check_{tag}.npz")["output"]
        e = rel(ours, run_ort(d / f"generator_{tag}.onnx", x6)["y"])
        print(f"translator {tag}: smirk vs onnxruntime: {e:.2e} "
              f"(output range {ours.min():.3f}..{ours.max():.3f}, std {ours.std():.3f})")
        worst.append(e)

    x3 = rng.random((1, 3, 224, 224), dtype=np.float32)
    np.savez(d / "check_in3.npz", images=x3)
    subprocess.run([a.smirk, "eval", "encoder", "--checkpoint", str(ref / "smirk_random.pt"),
                    "--images", str(d / "check_in3.npz"), "--out", str(d / "check_enc.npz")],
                   check=True)
    ours = np.load(d / "check_enc.npz")
    theirs = run_ort(ref / "smirk_encoder_random.onnx", x3)
    names = {"pose": "pose_params", "cam": "cam", "shape": "shape_params",
             "expression": "expression_params", "eyelid": "eyelid_params", "jaw": "jaw_params"}
    e = max(rel(ours[v], theirs[k]) for k, v in names.items())
    print(f"encoder: smirk vs onnxruntime (worst of 6 outputs): {e:.2e}")
    worst.append(e)
    if max(worst) > a.tol:
        sys.exit(f"error: outputs differ by {max(worst):.2e} > {a.tol:.0e}")
    print(f"ok: all within {a.tol:.0e}")


if __name__ == "__main__":
    main()
