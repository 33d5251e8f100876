#!/usr/bin/env python3
"""Checks the library's layering (docs/architecture.md): every `crate::` path in src/ points to
the same stage of the data flow or one below it, and no two modules of a stage import each other
(directly or round a loop). Prints the module graph with --graph. Exit 1 on a violation."""

import re
import sys
from pathlib import Path

# The stages, lowest first; a module may use its own stage and those before it.
STAGES = [
    ["error", "camera", "device", "params"],
    ["io"],
    ["kernels"],
    ["model"],
    ["render", "image"],
    ["pipeline"],
    ["eval", "track"],
    ["wasm"],
]
RANK = {m: i for i, stage in enumerate(STAGES) for m in stage}
# Within a stage: the plain types all use `error`, and `image` may use `render` (masks take the
# mesh checks and normals); not the other way round.
SAME_STAGE_ORDER = {
    ("camera", "error"),
    ("device", "error"),
    ("params", "error"),
    ("image", "render"),
}

SRC = Path(__file__).resolve().parent.parent / "src"
PATH = re.compile(r"\bcrate::([a-z_]+)(?:::([a-z_]+))?")


def unit(path: Path) -> tuple[str, str]:
    """(top-level module, its child) a source file belongs to: `model/flame/mirror.rs` →
    ("model", "flame"); `camera.rs` → ("camera", "")."""
    parts = path.relative_to(SRC).with_suffix("").parts
    if parts[-1] == "mod":
        parts = parts[:-1]
    return parts[0], (parts[1] if len(parts) > 1 else "")


def edges():
    out = set()
    for f in sorted(SRC.rglob("*.rs")):
        if f.parts[len(SRC.parts)] == "bin" or f.name == "lib.rs":
            continue
        top, child = unit(f)
        text = f.read_text()
        # Comments and doc links name modules without depending on them.
        code = "\n".join(l.split("//")[0] for l in text.splitlines())
        for m in PATH.finditer(code):
            to_top, to_child = m.group(1), m.group(2) or ""
            if to_top not in RANK:
                continue
            # Only modules count as children (`crate::kernels::relu` is an item of kernels).
            folder = SRC / to_top
            is_module = (folder / f"{to_child}.rs").exists() or (folder / to_child).is_dir()
            if to_top != top or not is_module:
                to_child = ""
            out.add(((top, child), (to_top, to_child), f))
    return out


def main() -> int:
    bad = []
    graph = {}
    for (top, child), (to_top, to_child), f in edges():
        if top not in RANK:
            bad.append(f"{f}: module {top} is in no stage (add it to STAGES)")
            continue
        if to_top != top:
            graph.setdefault(top, set()).add(to_top)
            if RANK[to_top] > RANK[top] or (
                RANK[to_top] == RANK[top] and (top, to_top) not in SAME_STAGE_ORDER
            ):
                bad.append(f"{f.relative_to(SRC.parent)}: {top} uses {to_top}, a later stage")
        elif child and to_child and child != to_child:
            graph.setdefault(f"{top}::{child}", set()).add(f"{top}::{to_child}")
    # Loops among the children of one module.
    def reach(a, seen):
        for b in graph.get(a, ()):
            if b not in seen:
                seen.add(b)
                reach(b, seen)
        return seen
    for a in sorted(graph):
        if "::" in a and a in reach(a, set()):
            bad.append(f"import loop through {a}: {sorted(graph[a])}")
    if "--graph" in sys.argv:
        for a in sorted(graph):
            print(f"{a} -> {', '.join(sorted(graph[a]))}")
    for b in bad:
        print(b, file=sys.stderr)
    print(f"layers: {len(bad)} problems")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
