#!/usr/bin/env python3
"""Time onnxruntime (CPU execution provider) on one ONNX model, batch 1, and print one JSON
line in the shape of `smirk bench`: median/min/mean of `iters` runs after the first call
(`first_ms`, session already built) and `warmup` more, the thread setting, and the process's
peak resident size (`peak_rss_mb`, getrusage: session load included).

  ort_bench.py MODEL.onnx --component encoder --threads 1 --iters 30
`--threads 0` is onnxruntime's default (intra-op threads = physical cores)."""

import argparse
import json
import resource
import statistics
import sys
import time

import numpy as np
import onnxruntime as ort


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--component", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=1)
    a = ap.parse_args()
    if a.iters < 1 or a.warmup < 0 or a.threads < 0:
        sys.exit("error: --iters must be >= 1, --warmup and --threads >= 0")
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    t = time.perf_counter()
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    load_ms = (time.perf_counter() - t) * 1e3
    inp = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else 1 for d in inp.shape]
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    feed = {inp.name: x}

    t = time.perf_counter()
    sess.run(None, feed)
    first = (time.perf_counter() - t) * 1e3
    print(f"{a.component}: first call {first:.1f} ms", file=sys.stderr)
    for _ in range(a.warmup):
        sess.run(None, feed)
    times, last = [], time.perf_counter()
    for i in range(a.iters):
        t = time.perf_counter()
        sess.run(None, feed)
        times.append((time.perf_counter() - t) * 1e3)
        if time.perf_counter() - last >= 1.0 or i + 1 == a.iters:
            print(f"{a.component}: {i + 1}/{a.iters} median {statistics.median(times):.1f} ms",
                  file=sys.stderr)
            last = time.perf_counter()
    r = lambda v: round(v, 3)
    print(json.dumps({
        "component": a.component,
        "median_ms": r(statistics.median(times)),
        "min_ms": r(min(times)),
        "mean_ms": r(statistics.fmean(times)),
        "batch": shape[0],
        "resolution": shape[-1],
        "backend": f"onnxruntime {ort.__version__} (CPU EP)",
        "threads": a.threads if a.threads else "default",
        "iters": a.iters,
        "warmup": a.warmup,
        "first_ms": r(first),
        "load_ms": r(load_ms),
        "peak_rss_mb": r(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }))


if __name__ == "__main__":
    main()
