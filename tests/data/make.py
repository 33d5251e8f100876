"""Writes the small pickles that tests/loaders.rs reads. Needs only numpy (2.x, so that the
numpy 2 module names `numpy._core.*` appear). Run from anywhere: python3 make.py"""

import collections
import io
import os
import pickle
import sys
import types
import zipfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def write(name, data):
    with open(os.path.join(HERE, name), "wb") as f:
        f.write(data)


shared = [1, 2]
sample = {
    "f32": np.arange(6, dtype=np.float32).reshape(2, 3),
    "f64_fortran": np.asfortranarray(np.arange(12, dtype=np.float64).reshape(3, 4) * 0.5),
    "i64": np.arange(-3, 3, dtype=np.int64),
    "i32": np.array([[-1, 2], [3, -4]], dtype=np.int32),
    "u32": np.array([0, 4294967295], dtype=np.uint32),
    "u8": np.array([0, 255, 7], dtype=np.uint8),
    "bool": np.array([True, False, True]),
    "scalar": np.float64(3.5),
    "int_scalar": np.int64(-7),
    "text": "h\u00e9llo \u2713",
    "big": 2**70,
    "neg": -123456789012,
    "nested": (1, [2.5, None, True], {"a": b"\x00\xff"}),
    "set": {3},
    "shared": [shared, shared],
}
for proto in (0, 2, 4, 5):
    write(f"sample_p{proto}.pkl", pickle.dumps(sample, protocol=proto))

cyclic = []
cyclic.append(cyclic)
write("cyclic.pkl", pickle.dumps(cyclic, protocol=2))


def tiny_flame():
    """A FLAME-structured model with V=4, J=2, K=3 blendshapes, F=2 faces."""
    v = 4
    return {
        "v_template": np.arange(v * 3, dtype=np.float64).reshape(v, 3),
        "shapedirs": np.ones((v, 3, 3)),
        "posedirs": np.zeros((v, 3, 9)),
        "J_regressor": np.full((2, v), 0.25),
        "weights": np.tile([0.5, 0.5], (v, 1)),
        "kintree_table": np.array([[4294967295, 0], [0, 1]], dtype=np.int64),
        "f": np.array([[0, 1, 2], [1, 2, 3]], dtype=np.uint32),
        "bs_style": "lbs",
    }


write("flame_tiny.pkl", pickle.dumps(tiny_flame(), protocol=2))
broken = tiny_flame()
del broken["shapedirs"]
write("flame_tiny_no_shapedirs.pkl", pickle.dumps(broken, protocol=2))


# A torch tensor pickled with plain pickle, in the zip storage format, built without torch:
# fake `torch` modules give the globals the names torch uses.
torch = types.ModuleType("torch")
torch_storage = types.ModuleType("torch.storage")
torch_utils = types.ModuleType("torch._utils")
sys.modules.update({"torch": torch, "torch.storage": torch_storage, "torch._utils": torch_utils})


class FloatStorage:
    pass


FloatStorage.__module__ = "torch"
torch.FloatStorage = FloatStorage


def _load_from_bytes(b):
    raise NotImplementedError


def _rebuild_tensor_v2(*args):
    raise NotImplementedError


_load_from_bytes.__module__ = "torch.storage"
torch_storage._load_from_bytes = _load_from_bytes
_rebuild_tensor_v2.__module__ = "torch._utils"
torch_utils._rebuild_tensor_v2 = _rebuild_tensor_v2


class StoragePickler(pickle.Pickler):
    def persistent_id(self, obj):
        if obj == "THE_STORAGE":
            return ("storage", FloatStorage, "0", "cpu", 6)
        return None


buf = io.BytesIO()
StoragePickler(buf, protocol=2).dump("THE_STORAGE")
archive = io.BytesIO()
with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as z:
    z.writestr("archive/data.pkl", buf.getvalue())
    z.writestr("archive/data/0", np.arange(6, dtype="<f4").tobytes())


class Storage:
    def __reduce__(self):
        return (_load_from_bytes, (archive.getvalue(),))


class Tensor:
    def __reduce__(self):
        # A transposed 3x2 view of the 6 stored elements: t[i, j] = storage[i + 3 j].
        return (_rebuild_tensor_v2, (Storage(), 0, (3, 2), (1, 3), False, collections.OrderedDict()))


write("torch_zip_tensor.pkl", pickle.dumps({"t": Tensor()}, protocol=2))
