#!/usr/bin/env python3
"""Convert the assets the render tests need into one plain .npz (numpy only).

Writes: faces (F x 3 u32), face_vertex_mask (u32), tri_<region> (u32 per region of
FLAME_masks_triangles.npy), and vertices_2 (8 x V x 3 f32): the FLAME mesh of render_ref.npz's
second expression (expression_params_2, jaw_params_2), computed by a small numpy FLAME on
flame_synthetic.npz so that npoints_2 / rendered_img_2 can be checked (render_ref.npz stores
only the first mesh). The numpy FLAME is validated against render_ref's `vertices` first.

usage: make_render_test_inputs.py SHARED_DIR OUT.npz
"""
import pickle
import sys

import numpy as np


def rodrigues(r):
    angle = np.linalg.norm(r + 1e-8)
    axis = r / angle
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def flame(m, lid_l, lid_r, shape, exp, pose, jaw, eyelid):
    n_exp = exp.shape[0]
    sd = np.concatenate([m["shapedirs"][:, :, : shape.shape[0]], m["shapedirs"][:, :, 300 : 300 + n_exp]], 2)
    betas = np.concatenate([shape, exp]).astype(np.float64)
    v_shaped = m["v_template"] + sd.astype(np.float64) @ betas
    joints = m["J_regressor"].astype(np.float64) @ v_shaped
    full = [pose, np.zeros(3), jaw, np.zeros(3), np.zeros(3)]
    rots = [rodrigues(np.asarray(p, np.float64)) for p in full]
    feat = np.concatenate([(r - np.eye(3)).ravel() for r in rots[1:]])
    pd = m["posedirs"].reshape(-1, 36).astype(np.float64)
    v_posed = v_shaped + (pd @ feat).reshape(-1, 3)
    parents = m["kintree_table"][0]
    world = []
    for j in range(5):
        t = np.eye(4)
        t[:3, :3] = rots[j]
        t[:3, 3] = joints[j] - (joints[parents[j]] if j > 0 else 0)
        world.append(t if j == 0 else world[parents[j]] @ t)
    rel = []
    for j in range(5):
        t = world[j].copy()
        t[:3, 3] -= world[j][:3, :3] @ joints[j]
        rel.append(t)
    rel = np.stack(rel)
    tv = np.einsum("vj,jab->vab", m["weights"].astype(np.float64), rel)
    vh = np.concatenate([v_posed, np.ones((v_posed.shape[0], 1))], 1)
    v = np.einsum("vab,vb->va", tv, vh)[:, :3]
    return v + lid_r * eyelid[1] + lid_l * eyelid[0]


def main():
    shared, out = sys.argv[1], sys.argv[2]
    a = f"{shared}/assets/smirk"
    masks = pickle.load(open(f"{a}/FLAME_masks.pkl", "rb"), encoding="latin1")
    tris = np.load(f"{a}/FLAME_masks_triangles.npy", allow_pickle=True).item()
    m = dict(np.load(f"{shared}/reference/flame_synthetic.npz"))
    lid_l, lid_r = np.load(f"{a}/l_eyelid.npy"), np.load(f"{a}/r_eyelid.npy")
    r = np.load(f"{shared}/reference/render_ref.npz")
    v1, v2 = [], []
    for i in range(r["cam"].shape[0]):
        args = (r["shape_params"][i], r["pose_params"][i], r["eyelid_params"][i])
        v1.append(flame(m, lid_l, lid_r, args[0], r["expression_params"][i], args[1], r["jaw_params"][i], args[2]))
        v2.append(flame(m, lid_l, lid_r, args[0], r["expression_params_2"][i], args[1], r["jaw_params_2"][i], args[2]))
    err = np.abs(np.stack(v1) - r["vertices"]).max()
    assert err < 1e-5, f"numpy FLAME disagrees with render_ref vertices by {err}"
    arrays = {
        "faces": m["f"].astype(np.uint32),
        "face_vertex_mask": masks["face"].astype(np.uint32),
        "vertices_2": np.stack(v2).astype(np.float32),
    }
    for k, v in tris.items():
        arrays[f"tri_{k}"] = np.asarray(v).astype(np.uint32)
    np.savez(out, **arrays)
    print(f"wrote {out} (numpy FLAME max error {err:.2e} m)")


if __name__ == "__main__":
    main()
