#!/usr/bin/env python3
"""Make the translator files the side-by-side benchmark runs, without PyTorch.

For a generator size (in, out, F, R) this writes, into OUT_DIR:
  generator_<tag>.onnx  the SMIRK U-Net (src/translator.rs, official src/smirk_generator.py)
                        built node by node with onnx.helper, opset 17, input `x` 1 x in x 224 x 224,
                        output `y`;
  smirk_<tag>.pt        a checkpoint in the released layout (`smirk_generator.*` with the
                        official key names, plus the `smirk_encoder.*` tensors of the fixture
                        checkpoint) that `smirk bench --checkpoint` and `smirk convert` read.
Both hold the same weights, so ours and onnxruntime run the identical network.

Tags: `fixture` (6/3/8/2, the weights of ../shared/reference/smirk_random.pt, to check this
builder against the fixture's torch export smirk_generator_random.onnx) and `released`
(6/3/32/5, random weights from a fixed seed, BatchNorm statistics randomised like the fixture's).

The .pt is a torch zip archive written by hand (pickle protocol 2 opcodes, one storage per
tensor); the reader below reads the fixture's the same way.
"""

import argparse
import io
import json
import pickle
import struct
import sys
import zipfile
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

# --------------------------------------------------------------------------- torch archives


class _Storage:
    def __init__(self, dtype):
        self.dtype = dtype


_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
}


def read_pt(path):
    """A torch checkpoint's state dict as numpy arrays (a plain or ordered dict of tensors)."""
    z = zipfile.ZipFile(path)
    names = z.namelist()
    pkl = next(n for n in names if n.endswith("/data.pkl"))
    root = pkl[: -len("data.pkl")]

    def rebuild(storage, offset, size, stride, *_):
        data, dtype = storage
        a = np.frombuffer(data, dtype=dtype)
        n = int(np.prod(size)) if size else 1
        if size and tuple(stride) != tuple(
            int(np.prod(size[i + 1 :])) for i in range(len(size))
        ):
            raise ValueError("non-contiguous tensor")
        return a[offset : offset + n].reshape(size).copy()

    class U(pickle.Unpickler):
        def find_class(self, module, name):
            if module == "torch._utils" and name == "_rebuild_tensor_v2":
                return rebuild
            if module == "torch" and name in _STORAGE_DTYPES:
                return _Storage(_STORAGE_DTYPES[name])
            if module == "collections" and name == "OrderedDict":
                import collections

                return collections.OrderedDict
            raise pickle.UnpicklingError(f"unexpected global {module}.{name}")

        def persistent_load(self, pid):
            _, storage, key, _, _ = pid
            return (z.read(f"{root}data/{key}"), storage.dtype)

    return dict(U(io.BytesIO(z.read(pkl))).load())


def _binunicode(s):
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _int(v):
    if 0 <= v < 256:
        return b"K" + bytes([v])
    if 0 <= v < 65536:
        return b"M" + struct.pack("<H", v)
    return b"J" + struct.pack("<i", v)


def write_pt(path, tensors, archive="smirk_bench"):
    """Write `tensors` (name → numpy array; float32 or int64) as a torch zip checkpoint."""
    p = bytearray(b"\x80\x02}(")  # PROTO 2, EMPTY_DICT, MARK
    blobs = []
    for i, (name, a) in enumerate(tensors.items()):
        a = np.asarray(a).copy(order="C")  # (ascontiguousarray makes 0-d arrays 1-d)
        storage = {np.dtype(np.float32): "FloatStorage", np.dtype(np.int64): "LongStorage"}[
            a.dtype
        ]
        p += _binunicode(name)
        p += b"ctorch._utils\n_rebuild_tensor_v2\n"
        p += b"(("  # MARK (args), MARK (persistent id)
        p += _binunicode("storage") + f"ctorch\n{storage}\n".encode()
        p += _binunicode(str(i)) + _binunicode("cpu") + _int(a.size) + b"t"  # TUPLE
        p += b"Q"  # BINPERSID
        p += _int(0)
        p += b"(" + b"".join(_int(d) for d in a.shape) + b"t"
        strides = [int(np.prod(a.shape[j + 1 :])) for j in range(a.ndim)]
        p += b"(" + b"".join(_int(s) for s in strides) + b"t"
        p += b"\x89"  # NEWFALSE (requires_grad)
        p += b"ccollections\nOrderedDict\n)R"  # backward hooks: OrderedDict()
        p += b"tR"  # TUPLE, REDUCE
        blobs.append(a.tobytes())
    p += b"u."  # SETITEMS, STOP
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{archive}/data.pkl", bytes(p))
        z.writestr(f"{archive}/.format_version", "1")
        z.writestr(f"{archive}/.storage_alignment", "64")
        z.writestr(f"{archive}/byteorder", "little")
        for i, b in enumerate(blobs):
            z.writestr(f"{archive}/data/{i}", b)
        z.writestr(f"{archive}/version", "3\n")


# --------------------------------------------------------------------------- the generator


def generator_keys(cin, cout, f, r):
    """(key, shape) of the official generator's state dict (no `smirk_generator.` prefix)."""
    keys = []

    def bn(name, c):
        keys.extend(
            [
                (f"{name}.weight", (c,)),
                (f"{name}.bias", (c,)),
                (f"{name}.running_mean", (c,)),
                (f"{name}.running_var", (c,)),
                (f"{name}.num_batches_tracked", ()),
            ]
        )

    def block(prefix, short, a, b):
        keys.append((f"{prefix}.{short}conv1.weight", (b, a, 3, 3)))
        bn(f"{prefix}.{short}norm1", b)
        keys.append((f"{prefix}.{short}conv2.weight", (b, b, 3, 3)))
        bn(f"{prefix}.{short}norm2", b)

    chans = [cin, f, 2 * f, 4 * f, 8 * f]
    for i in range(4):
        block(f"encoder{i + 1}", f"enc{i + 1}", chans[i], chans[i + 1])
    block("bottleneck", "bottleneck", 8 * f, 16 * f)
    for i in range(r):
        keys.append((f"resnet_blocks.{i}.conv_block.1.weight", (16 * f, 16 * f, 3, 3)))
        bn(f"resnet_blocks.{i}.conv_block.2", 16 * f)
        keys.append((f"resnet_blocks.{i}.conv_block.5.weight", (16 * f, 16 * f, 3, 3)))
        bn(f"resnet_blocks.{i}.conv_block.6", 16 * f)
    for lvl, c in zip([4, 3, 2, 1], [8 * f, 4 * f, 2 * f, f]):
        keys.append((f"upconv{lvl}.weight", (2 * c, c, 2, 2)))
        keys.append((f"upconv{lvl}.bias", (c,)))
        block(f"decoder{lvl}", f"dec{lvl}", 2 * c, c)
    keys.append(("conv.weight", (cout, f, 1, 1)))
    keys.append(("conv.bias", (cout,)))
    return keys


def random_generator(cin, cout, f, r, seed=0):
    """Random weights in the official layout: He-scaled convolutions, BatchNorm affine and
    running statistics drawn around identity, so activations keep a realistic range."""
    rng = np.random.default_rng(seed)
    w = {}
    for k, shape in generator_keys(cin, cout, f, r):
        if k.endswith("num_batches_tracked"):
            w[k] = np.array(0, dtype=np.int64)
        elif k.endswith("running_mean"):
            w[k] = rng.normal(0, 0.1, shape).astype(np.float32)
        elif k.endswith("running_var"):
            w[k] = rng.uniform(0.5, 1.5, shape).astype(np.float32)
        elif len(shape) == 1 and k.endswith(".weight"):  # BatchNorm scale
            w[k] = rng.uniform(0.5, 1.5, shape).astype(np.float32)
        elif k.endswith(".bias"):  # BatchNorm shift, transposed-conv and final conv bias
            w[k] = rng.normal(0, 0.1, shape).astype(np.float32)
        else:
            fan_in = int(np.prod(shape[1:])) if not k.startswith("upconv") else shape[0]
            scale = np.sqrt(2.0 / fan_in)
            if k.startswith("resnet_blocks"):
                scale *= 0.5  # the residual sum should not blow up over R blocks
            if k == "conv.weight":
                scale *= 0.05  # keep the sigmoid out of saturation
            w[k] = rng.normal(0, scale, shape).astype(np.float32)
    return w


def generator_onnx(w, cin, cout, f, r, size=224):
    """The generator as an ONNX graph over the weights `w` (official names)."""
    nodes, inits = [], {}
    count = [0]

    def name(base):
        count[0] += 1
        return f"{base}_{count[0]}"

    def init(key):
        if key not in inits:
            inits[key] = numpy_helper.from_array(w[key].astype(np.float32), key)
        return key

    def conv(x, wkey, bkey=None, pad=1):
        y = name("conv")
        ins = [x, init(wkey)] + ([init(bkey)] if bkey else [])
        k = w[wkey].shape[2]
        nodes.append(
            helper.make_node(
                "Conv", ins, [y], kernel_shape=[k, k], pads=[pad] * 4, strides=[1, 1]
            )
        )
        return y

    def bn(x, prefix):
        y = name("bn")
        ins = [x] + [init(f"{prefix}.{s}") for s in ("weight", "bias", "running_mean", "running_var")]
        nodes.append(helper.make_node("BatchNormalization", ins, [y], epsilon=1e-5))
        return y

    def op(kind, ins, **attrs):
        y = name(kind.lower())
        nodes.append(helper.make_node(kind, ins, [y], **attrs))
        return y

    def block(x, prefix, short):
        h = op("Relu", [bn(conv(x, f"{prefix}.{short}conv1.weight"), f"{prefix}.{short}norm1")])
        return op("Relu", [bn(conv(h, f"{prefix}.{short}conv2.weight"), f"{prefix}.{short}norm2")])

    pads = numpy_helper.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], dtype=np.int64), "reflect_pads")
    inits["reflect_pads"] = pads

    def reflect(x):
        return op("Pad", [x, "reflect_pads"], mode="reflect")

    def pool(x):
        return op("MaxPool", [x], kernel_shape=[2, 2], strides=[2, 2])

    e1 = block("x", "encoder1", "enc1")
    e2 = block(pool(e1), "encoder2", "enc2")
    e3 = block(pool(e2), "encoder3", "enc3")
    e4 = block(pool(e3), "encoder4", "enc4")
    b = block(pool(e4), "bottleneck", "bottleneck")
    for i in range(r):
        p = f"resnet_blocks.{i}.conv_block"
        h = op("Relu", [bn(conv(reflect(b), f"{p}.1.weight", pad=0), f"{p}.2")])
        h = bn(conv(reflect(h), f"{p}.5.weight", pad=0), f"{p}.6")
        b = op("Add", [b, h])
    d = b
    for lvl, skip in zip([4, 3, 2, 1], [e4, e3, e2, e1]):
        u = op(
            "ConvTranspose",
            [d, init(f"upconv{lvl}.weight"), init(f"upconv{lvl}.bias")],
            kernel_shape=[2, 2],
            strides=[2, 2],
        )
        d = block(op("Concat", [u, skip], axis=1), f"decoder{lvl}", f"dec{lvl}")
    y = conv(d, "conv.weight", "conv.bias", pad=0)
    nodes.append(helper.make_node("Sigmoid", [y], ["y"]))
    graph = helper.make_graph(
        nodes,
        "smirk_generator",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, cin, size, size])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, cout, size, size])],
        initializer=list(inits.values()),
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def strip(weights, prefix):
    return {k[len(prefix) :]: v for k, v in weights.items() if k.startswith(prefix)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", default="../shared/reference")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", help="a ../shared/data folder: write face.npy / face.json / face.txt "
                    "(the first image's 478 landmarks and its path) for the pipeline runs")
    args = ap.parse_args()
    ref, out = Path(args.reference), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fixture = read_pt(ref / "smirk_random.pt")
    encoder = {k: v for k, v in fixture.items() if k.startswith("smirk_encoder.")}

    # Fixture size: the fixture's own generator weights.
    g = strip(fixture, "smirk_generator.")
    first, last = g["encoder1.enc1conv1.weight"], g["conv.weight"]
    r = sum(1 for k in g if k.endswith(".conv_block.1.weight"))
    sizes = {"fixture": (first.shape[1], last.shape[0], first.shape[0], r), "released": (6, 3, 32, 5)}
    expect = sorted(k for k, _ in generator_keys(*sizes["fixture"]))
    if sorted(g) != expect:
        sys.exit(f"fixture generator keys differ from the builder's: {sorted(set(g) ^ set(expect))[:5]}")
    full = json.loads((ref / "generator_full_keys.json").read_text())
    if dict((k, list(s)) for k, s in generator_keys(*sizes["released"])) != full:
        sys.exit("released-size keys differ from generator_full_keys.json")
    weights = {"fixture": g, "released": random_generator(*sizes["released"], seed=args.seed)}

    for tag, (cin, cout, f, r) in sizes.items():
        w = weights[tag]
        onnx.save(generator_onnx(w, cin, cout, f, r), out / f"generator_{tag}.onnx")
        ckpt = dict(encoder)
        ckpt.update({f"smirk_generator.{k}": v for k, v in w.items()})
        write_pt(out / f"smirk_{tag}.pt", ckpt)
        print(f"{tag}: in={cin} out={cout} F={f} R={r}: {out}/generator_{tag}.onnx, {out}/smirk_{tag}.pt")
    if args.data:
        data = Path(args.data)
        lm = np.load(data / "landmarks.npz")
        names = [str(n) for n in lm["names"]]
        i = next((j for j, n in enumerate(names) if n.startswith("neutral_front")), 0)
        pts = lm["landmarks"][i].astype(np.float32)
        np.save(out / "face.npy", pts)
        (out / "face.json").write_text(json.dumps(pts.tolist()))
        (out / "face.txt").write_text(str((data / "images" / names[i]).resolve()) + "\n")
        print(f"face: {names[i]} ({pts.shape[0]} landmarks)")
    # The hand-written archive reads back.
    back = read_pt(out / "smirk_released.pt")
    assert all(np.array_equal(back[f"smirk_generator.{k}"], v) for k, v in weights["released"].items())


if __name__ == "__main__":
    main()
