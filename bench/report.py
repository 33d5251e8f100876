#!/usr/bin/env python3
"""bench/RESULTS.md from the JSON lines scripts/bench.sh recorded (out/bench/results.jsonl)."""

import argparse
import datetime
import json
import platform
import subprocess
from pathlib import Path


def sh(*cmd):
    try:
        return subprocess.run(cmd, capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return ""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", required=True)
    ap.add_argument("--dir", required=True)
    ap.add_argument("--seconds", type=int, default=0)
    ap.add_argument("--paused", default="0")
    a = ap.parse_args()
    d = Path(a.dir)
    # A row recorded in several rounds (BENCH_ROUNDS) is its median round (the lower middle of
    # an even count); the rounds themselves stay in `recorded` for their spread.
    recorded = {}
    for line in Path(a.results).read_text().splitlines():
        r = json.loads(line)
        recorded.setdefault(r["id"], []).append(r.get("result") or {"error": r.get("error", "?")})
    rows = {}
    for id_, results in recorded.items():
        ok = [r for r in results if "error" not in r and r.get("median_ms") is not None]
        if not ok:
            rows[id_] = results[-1]
            continue
        ok.sort(key=lambda r: r["median_ms"])
        rows[id_] = ok[(len(ok) - 1) // 2]
    n_rounds = max(len(v) for v in recorded.values()) if recorded else 1

    def get(id_, key="median_ms"):
        r = rows.get(id_)
        if r is None or "error" in r:
            return None
        return r.get(key)

    def stage(id_, name, key="stages_median_ms"):
        r = rows.get(id_)
        if r is None or "error" in r:
            return None
        return (r.get(key) or {}).get(name)

    def f(v, unit=""):
        if v is None:
            return "—"
        return f"{v:,.1f}{unit}" if v < 1000 else f"{v:,.0f}{unit}"

    def ratio(a_, b_):
        return "—" if a_ is None or b_ is None else f"**{a_ / b_:.2f}x**"

    def err(id_):
        r = rows.get(id_)
        return f" (failed: {r['error'][:120]})" if r and "error" in r else ""

    out = []
    w = out.append
    lscpu = sh("lscpu")
    model = next((l.split(":", 1)[1].strip() for l in lscpu.splitlines() if l.startswith("Model name")), "?")
    cores = next((l.split(":", 1)[1].strip() for l in lscpu.splitlines() if l.startswith("CPU(s)")), "?")
    # Two vCPUs that are one core's SMT siblings share its vector units: the all-core rows
    # then say little about scaling.
    smt = next((l.split(":", 1)[1].strip() for l in lscpu.splitlines() if l.startswith("Thread(s) per core")), "?")
    flags = next((l for l in lscpu.splitlines() if l.startswith("Flags")), "")
    isa = ", ".join(x for x in ("avx2", "fma", "avx512f", "avx512_vnni", "amx_tile") if f" {x}" in flags)
    ort_v = get("native.encoder.ort1", "backend") or "onnxruntime"
    ortw_v = get("wasm.encoder.ort", "backend") or "onnxruntime-web"
    node_v = get("wasm.encoder.ort", "node") or sh("node", "--version")
    w("# Speed: smirk vs onnxruntime, side by side")
    w("")
    w(f"Written by `scripts/bench.sh` on {datetime.date.today().isoformat()} "
      f"(commit `{sh('git', 'rev-parse', '--short', 'HEAD')}`, plus the working tree of the run). "
      "Batch 1, 224x224, median of the timed calls after a first call and one warm-up; "
      "**random weights** (the fixtures' and, for the released size, generated ones) — "
      "speed does not depend on the values. Every number below comes from this one run.")
    w("")
    w(f"- Machine: {model}, {cores} CPUs ({smt} thread(s) per core as the OS sees it; {isa}), {platform.system()} {platform.release()}; "
      f"rustc `{sh('rustc', '--version')}`; {ort_v}; {ortw_v} in Node {node_v}.")
    w(f"- Load: the training job (`smirk-trainer`) was "
      f"{'paused (SIGSTOP) while timing' if a.paused == '1' else 'not paused (none was running, or BENCH_PAUSE_TRAINER unset)'}; timing took "
      f"{a.seconds} s. Other processes at the start: see `out/bench/load_before.txt` "
      f"(`{(d / 'load_before.txt').read_text().splitlines()[0].strip() if (d / 'load_before.txt').exists() else ''}`).")
    if n_rounds > 1:
        def per_round(ours, theirs):
            o, t = (recorded.get(k, []) for k in (ours, theirs))
            rs = [a_["median_ms"] / b_["median_ms"] for a_, b_ in zip(o, t)
                  if a_.get("median_ms") and b_.get("median_ms")]
            return f"{min(rs):.2f}–{max(rs):.2f}x" if rs else "—"
        pairs = [("encoder", "encoder", "ort1"), ("fixture translator", "tr_fixture", "ort1"),
                 ("released translator", "tr_released", "ort1")]
        spread = ", ".join(f"{name} {per_round(f'native.{k}.ours', f'native.{k}.{t}')}" for name, k, t in pairs)
        spread_t = ", ".join(f"{name} {per_round(f'native.{k}.threads', f'native.{k}.ortN')}"
                             for name, k, _ in pairs)
        w(f"- Rounds: the native ours / onnxruntime rows ran {n_rounds} times over, every row once a "
          "round (`BENCH_ROUNDS`); each is its median round. Ours / onnxruntime round by round, "
          f"1 thread: {spread}; defaults (every core) against onnxruntime's default: {spread_t}.")
    agreement = (d / "agreement.txt").read_text().strip() if (d / "agreement.txt").exists() else ""
    w("- Same network, same weights: " + "; ".join(agreement.splitlines()) + ".")
    for fname, what in [("agreement_wasm_scalar.txt", "wasm: the shipped SIMD128 build against the scalar one")]:
        if (d / fname).exists():
            w(f"- {what}: " + "; ".join((d / fname).read_text().strip().splitlines()) + ".")
    threads = get("native.encoder.ours", "threads")
    w(f"- Ours runs on the CPU natively on every core by default and on **{threads or '?'} thread(s)** "
      "with `--threads 1` (`threads` in the JSON; see docs/performance.md): the encoder and translator in "
      "inference form (BatchNorm folded into the convolutions) on smirk's CPU kernels "
      "(`src/kernels`: depthwise/pointwise convolutions, Winograd F(2x2,3x3), gemm with AVX-512; "
      "SIMD128 in wasm), the rest on burn's `flex` backend; \"before\" is the same networks on "
      "burn flex's convolutions (`--burn-kernels`). onnxruntime is shown with 1 intra-op thread "
      "and with its default (all cores). In wasm both sides run on 1 thread.")
    w("")

    w("## Native CPU")
    w("")
    tthreads = get("native.encoder.threads", "threads")
    w(f"| network | ours ({threads or '?'} thread) | onnxruntime 1 thread | ours / ort-1 | onnxruntime default threads | ours / ort-default | ours by default ({tthreads or '?'} threads) | default / ort-default | ours on burn's convolutions (before) | before / ort-1 | target |")
    w("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for key, name in [
        ("encoder", "encoder (3x MobileNetV3, 0.46 GMAC)"),
        ("tr_fixture", "translator, fixture size 6/3/8/2"),
        ("tr_released", "translator, released size 6/3/32/5 (13.9 GMAC)"),
    ]:
        o, t1, tn, th, sm = (get(f"native.{key}.{s}") for s in ("ours", "ort1", "ortN", "threads", "burn"))
        w(f"| {name} | {f(o, ' ms')}{err(f'native.{key}.ours')} | {f(t1, ' ms')} | {ratio(o, t1)} | "
          f"{f(tn, ' ms')} | {ratio(o, tn)} | {f(th, ' ms')} | {ratio(th, tn)} | {f(sm, ' ms')} | {ratio(sm, t1)} | ≤ 1.0x |")
    w("")
    w("Other components, ours (native CPU):")
    w("")
    w("| component | median | min | first call |")
    w("|---|---:|---:|---:|")
    for id_, name in [
        ("native.flame.ours", "FLAME forward (+ vertices, landmarks to host)"),
        ("native.render.ours", "projection + rasterizer (224)"),
        ("native.reconstruct.ours", "`reconstruct`, fixture bundle (crop, encoder, FLAME + render, mask, translator 6/3/8/2)"),
        ("native.edit_released.ours", "`edit`, released-size translator (FLAME + render, mask, translator)"),
    ]:
        w(f"| {name} | {f(get(id_), ' ms')}{err(id_)} | {f(get(id_, 'min_ms'), ' ms')} | {f(get(id_, 'first_ms'), ' ms')} |")
    for id_ in ("native.reconstruct.ours", "native.edit_released.ours"):
        s = get(id_, "stages_median_ms")
        if s:
            w("")
            w(f"`{id_}` stages (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in s.items()))
    w("")

    w("## wasm in Node (1 thread)")
    w("")
    w("Ours: the npm package (`pkg/`, `scripts/build-pkg.sh`), stage times from `reconstruct` / "
      "`edit` (`timings`); theirs: onnxruntime-web, wasm execution provider, `numThreads = 1`, "
      "on the same ONNX files.")
    w("")
    w("| network | ours (SIMD128 build, shipped) | onnxruntime-web | ours / theirs | ours, scalar build (`BENCH_SCALAR=1`) | scalar / theirs | target |")
    w("|---|---:|---:|---:|---:|---:|---|")
    for name, src, st, tid in [
        ("encoder", "reconstruct", "encoder", "wasm.encoder.ort"),
        ("translator, fixture size 6/3/8/2", "reconstruct", "translator", "wasm.tr_fixture.ort"),
        ("translator, released size 6/3/32/5", "edit_released", "translator", "wasm.tr_released.ort"),
    ]:
        o = stage(f"wasm.{src}.ours", st)
        sm = stage(f"wasm.{src}.scalar", st)
        w(f"| {name} | {f(o, ' ms')} | {f(get(tid), ' ms')}{err(tid)} | {ratio(o, get(tid))} | "
          f"{f(sm, ' ms')} | {ratio(sm, get(tid))} | ≤ 0.7x |")
    w("")
    def no_tr(id_):
        s = get(id_, "stages_median_ms") or {}
        return sum(v for k, v in s.items() if k in ("crop", "encoder", "flame+render")) if s else None

    w("| end to end (wasm, CPU) | ours (SIMD128, shipped) | ours, scalar build (`BENCH_SCALAR=1`) | target |")
    w("|---|---:|---:|---|")
    w(f"| `reconstruct` without the translator (crop + encoder + FLAME + render, stage medians) | "
      f"{f(no_tr('wasm.reconstruct.ours'), ' ms')} | {f(no_tr('wasm.reconstruct.scalar'), ' ms')} | < 150 ms |")
    w(f"| `reconstruct`, fixture bundle, all stages | {f(get('wasm.reconstruct.ours'), ' ms')} | "
      f"{f(get('wasm.reconstruct.scalar'), ' ms')} | |")
    w(f"| `edit`, released-size translator (FLAME + render, mask, translator) | "
      f"{f(get('wasm.edit_released.ours'), ' ms')} | {f(get('wasm.edit_released.scalar'), ' ms')} | < 1,000 ms |")
    for id_ in ("wasm.reconstruct.ours", "wasm.edit_released.ours", "wasm.reconstruct.scalar", "wasm.edit_released.scalar"):
        st = get(id_, "stages_median_ms")
        if st:
            w("")
            w(f"`{id_}` stages (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in st.items()))
    w("")

    w("## Peak resident size (each measurement its own process; loading included)")
    w("")
    w("| measurement | ours | theirs |")
    w("|---|---:|---:|")
    for name, o, t in [
        ("native encoder (ours loads the whole fixture .pt)", "native.encoder.ours", "native.encoder.ort1"),
        ("native translator 6/3/8/2", "native.tr_fixture.ours", "native.tr_fixture.ort1"),
        ("native translator 6/3/32/5", "native.tr_released.ours", "native.tr_released.ort1"),
        ("wasm encoder (ours: whole `reconstruct`, fixture bundle)", "wasm.reconstruct.ours", "wasm.encoder.ort"),
        ("wasm translator 6/3/32/5 (ours: `edit`, released bundle)", "wasm.edit_released.ours", "wasm.tr_released.ort"),
    ]:
        w(f"| {name} | {f(get(o, 'peak_rss_mb'), ' MiB')} | {f(get(t, 'peak_rss_mb'), ' MiB')} |")
    w("")

    def wasm_memory(id_, at="loaded"):
        for m in get(id_, "memory") or []:
            if m.get("at") == at:
                return m.get("wasm_memory_mb")
        return None

    w("## Loading in Node (bytes in, model ready)")
    w("")
    w("Ours: `Smirk.load` of a whole bundle (face model, encoder and translator); theirs: "
      "`InferenceSession.create` of one network's ONNX file. Wasm linear memory: ours after "
      "loading (it only grows, so this is the loader's high-water mark).")
    w("")
    w("| measurement | ours | theirs | ours: wasm memory after load |")
    w("|---|---:|---:|---:|")
    for name, o, t in [
        ("fixture bundle / encoder ONNX", "wasm.reconstruct.ours", "wasm.encoder.ort"),
        ("released-size bundle (167 MB, f32) / translator 6/3/32/5 ONNX", "wasm.edit_released.ours", "wasm.tr_released.ort"),
    ]:
        w(f"| {name} | {f(get(o, 'load_ms'), ' ms')} | {f(get(t, 'load_ms'), ' ms')} | {f(wasm_memory(o), ' MiB')} |")
    w("")

    w("## First call vs steady state")
    w("")
    w("| measurement | first call | steady (median) |")
    w("|---|---:|---:|")
    for id_ in sorted(rows):
        if id_.startswith("wgpu."):
            continue
        w(f"| `{id_}` | {f(get(id_, 'first_ms'), ' ms')} | {f(get(id_), ' ms')}{err(id_)} |")
    w("")

    if not any(k.startswith("wgpu.") for k in rows):
        w("## wgpu, natively")
        w("")
        w("Not timed in this run (`BENCH_WGPU=0`); the last run that did is in this file's git history.")
        w("")
    if any(k.startswith("wgpu.") for k in rows):
        adapter = (d / "wgpu_adapter.txt").read_text().strip() if (d / "wgpu_adapter.txt").exists() else ""
        names = sorted({l.split("=", 1)[1].strip() for l in adapter.splitlines() if "deviceName" in l})
        w("## wgpu, natively")
        w("")
        w(f"burn-wgpu on {', '.join(names) or 'the default adapter'} (no GPU on this machine: "
          "lavapipe is Mesa's CPU Vulkan driver, so these numbers say what the first-run costs "
          "are and that the path works, not how fast a GPU is). One call = upload, forward, "
          "readback; the first call includes shader compilation and autotuning.")
        w("")
        w("| component | first call | steady (median) | min | stages (median ms) |")
        w("|---|---:|---:|---:|---|")
        for id_, name in [
            ("wgpu.encoder.ours", "encoder"),
            ("wgpu.tr_fixture.ours", "translator 6/3/8/2"),
            ("wgpu.tr_released.ours", "translator 6/3/32/5"),
            ("wgpu.flame.ours", "FLAME"),
            ("wgpu.reconstruct.ours", "`reconstruct`, fixture bundle"),
        ]:
            st = get(id_, "stages_median_ms")
            first = get(id_, "stages_first_ms")
            stxt = ", ".join(f"{k} {v:.0f} (first {first.get(k, 0):.0f})" for k, v in st.items()) if st else ""
            w(f"| {name} | {f(get(id_, 'first_ms'), ' ms')}{err(id_)} | {f(get(id_), ' ms')} | "
              f"{f(get(id_, 'min_ms'), ' ms')} | {stxt} |")
        w("")

    w("## Reproduce")
    w("")
    w("```sh")
    w("BENCH_PAUSE_TRAINER=1 scripts/bench.sh   # writes this file; raw JSON lines in out/bench/results.jsonl")
    w("smirk bench --component encoder --checkpoint ../shared/reference/smirk_random.pt --iters 20")
    w("smirk bench --component translator --random 6,3,32,5 --iters 5 [--device wgpu]")
    w("```")
    print("\n".join(out))


if __name__ == "__main__":
    main()
