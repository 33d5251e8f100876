#!/usr/bin/env python3
"""Builds smirk-rs's open face model from MediaPipe face-mesh geometry alone.

A FLAME-structured morphable model (template, identity and expression bases, a 5-joint tree
with a jaw and LBS weights, two eyelid blendshapes, the 105-point MediaPipe landmark embedding,
FAN-68 embeddings and region masks) on MediaPipe's 468-vertex face mesh, so the library's FLAME
code path runs it unchanged. Nothing here comes from FLAME or from SMIRK's FLAME-derived assets.

Inputs (see open-model/README.md for their licences):
  * the mesh topology: `FACEMESH_TESSELATION` and the region contours of the PyPI package
    `mediapipe==0.10.21` (Apache-2.0), read from the installed package;
  * 3D face-mesh landmarks (x, y, z; `prepare_landmarks.py --3d`) of the photos in
    ../shared/data: london neutral + canada (identity), london smiling - neutral of the same
    person and utkface minus its identity part (expression).

Method: generalised Procrustes alignment (similarity, weighted to the upper face so that mouth
movement does not tilt the alignment), metric scale from a 9.5 cm outer-eye-corner distance,
the template's similarity motions projected out of the data (pose and camera own those),
PCA of the neutral faces for identity, PCA of identity-free residuals for expression (both
scaled by their standard deviations, as FLAME's bases are), a jaw hinge and jaw skinning weights
from the lip contours, eyelid closure fields from the eye contours.

Writes OUT/open_face_model.npz (FLAME's array names + `shape_components`) and, in OUT/assets/,
the six asset files in SMIRK's formats; then `smirk convert --flame OUT/open_face_model.npz
--assets OUT/assets` makes a bundle. Deterministic: same inputs, same bytes.

    python open-model/build_face_model.py --landmarks-dir DIR --out OUT
"""
import argparse
import collections
import json
import os
import pickle
import sys

import numpy as np

N_VERTS = 468
N_SHAPE = 40
N_EXP = 50
HOLDOUT_SUFFIX = "9.jpg.chip.jpg"
EYE_CORNER_DISTANCE_M = 0.095  # outer eye corners (33, 263): a typical adult value
# 68 FAN points on MediaPipe's mesh (jaw 17, brows 10, nose 9, eyes 12, mouth 20): the
# correspondence in common use between the two landmark schemes, chosen by hand on the mesh.
FAN68 = [162, 234, 93, 58, 172, 136, 149, 148, 152, 377, 378, 365, 397, 288, 323, 454, 389,
         71, 63, 105, 66, 107, 336, 296, 334, 293, 301,
         168, 197, 5, 4, 75, 97, 2, 326, 305,
         33, 160, 158, 133, 153, 144, 362, 385, 387, 263, 373, 380,
         61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,
         78, 82, 13, 312, 308, 317, 14, 87]


def log(*a):
    print(*a, file=sys.stderr)


def mediapipe_topology():
    """Triangles (consistently wound) and contour vertex sets from the mediapipe package."""
    from mediapipe.python.solutions import face_mesh_connections as c

    directed = sorted(c.FACEMESH_TESSELATION)
    und = collections.defaultdict(set)
    for a, b in directed:
        und[a].add(b)
        und[b].add(a)
    tris = set()
    for a, b in directed:
        for k in und[a] & und[b]:
            tris.add(tuple(sorted((a, b, k))))
    tris = sorted(tris)
    # Keep only 3-cliques that are faces: each edge is shared by at most two triangles; drop
    # cliques whose every edge is already shared by two others (separating triangles).
    edge_count = collections.Counter()
    for t in tris:
        for e in ((t[0], t[1]), (t[1], t[2]), (t[0], t[2])):
            edge_count[e] += 1
    faces = [t for t in tris if not all(edge_count[e] > 2 for e in ((t[0], t[1]), (t[1], t[2]), (t[0], t[2])))]

    def verts(conn):
        return sorted({v for e in conn for v in e})

    regions = {
        "lips": verts(c.FACEMESH_LIPS),
        "left_eye": verts(c.FACEMESH_LEFT_EYE),
        "right_eye": verts(c.FACEMESH_RIGHT_EYE),
        "left_eyebrow": verts(c.FACEMESH_LEFT_EYEBROW),
        "right_eyebrow": verts(c.FACEMESH_RIGHT_EYEBROW),
        "nose": verts(c.FACEMESH_NOSE),
        "face_oval": verts(c.FACEMESH_FACE_OVAL),
    }
    return np.array(faces, dtype=np.int64), regions, {k: sorted(getattr(c, k)) for k in
                                                      ["FACEMESH_LEFT_EYE", "FACEMESH_RIGHT_EYE", "FACEMESH_LIPS"]}


def orient(faces, verts):
    """Wind every triangle consistently, normals towards the viewer (+z) on the front."""
    faces = faces.copy()
    # Propagate orientation across shared edges, starting from the most frontal triangle.
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    by_edge = collections.defaultdict(list)
    for i, t in enumerate(faces):
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            by_edge[frozenset((a, b))].append(i)
    start = int(np.argmax(n[:, 2] / (np.linalg.norm(n, axis=1) + 1e-12)))
    if n[start, 2] < 0:
        faces[start] = faces[start][[0, 2, 1]]
    done = {start}
    queue = collections.deque([start])
    while queue:
        i = queue.popleft()
        t = faces[i]
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            for j in by_edge[frozenset((a, b))]:
                if j in done:
                    continue
                u = faces[j]
                # a consistent neighbour traverses the shared edge as (b, a)
                directed = {(u[0], u[1]), (u[1], u[2]), (u[2], u[0])}
                if (a, b) in directed:
                    faces[j] = u[[0, 2, 1]]
                done.add(j)
                queue.append(j)
    if len(done) != len(faces):
        raise SystemExit(f"mesh is not connected: {len(faces) - len(done)} triangles unreached")
    return faces


def load_landmarks(path):
    d = np.load(path)
    names = [str(n) for n in d["names"]]
    lm = d["landmarks"].astype(np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (478, 3):
        raise SystemExit(f"{path}: expected N x 478 x 3 landmarks (prepare_landmarks.py --3d), got {lm.shape}")
    # photo pixels (x right, y down, z away from the camera) -> model axes (x right, y up, z to viewer)
    pts = lm[:, :N_VERTS] * np.array([1.0, -1.0, -1.0])
    return names, pts


def similarity(src, dst, w):
    """Weighted similarity transform (scale, rotation, translation) taking src onto dst."""
    w = w / w.sum()
    ms, md = (w[:, None] * src).sum(0), (w[:, None] * dst).sum(0)
    a, b = src - ms, dst - md
    cov = (w[:, None] * b).T @ a
    u, s, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    D = np.diag([1.0, 1.0, d])
    r = u @ D @ vt
    scale = (s * np.diag(D)).sum() / (w * (a ** 2).sum(1)).sum()
    return scale * a @ r.T + md


def align_all(shapes, w, iters=8):
    ref = shapes[0] - shapes[0].mean(0)
    for _ in range(iters):
        aligned = np.stack([similarity(s, ref, w) for s in shapes])
        new = aligned.mean(0)
        new -= (w[:, None] * new).sum(0) / w.sum()
        new /= np.sqrt((w * (new ** 2).sum(1)).sum() / w.sum())
        ref = new
    return aligned, ref


def pca(x, k):
    """Top-k principal directions of rows of x (already centred) and their standard deviations."""
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    std = s / np.sqrt(max(len(x) - 1, 1))
    # fix the sign: largest-magnitude coordinate positive, so the basis is reproducible
    for i in range(vt.shape[0]):
        if vt[i, np.argmax(np.abs(vt[i]))] < 0:
            vt[i] *= -1
    return vt[:k], std[:k], (s ** 2)


def smooth(values, faces, fixed, iters):
    """Laplacian smoothing of a per-vertex scalar over the mesh, keeping `fixed` vertices."""
    nb = collections.defaultdict(set)
    for t in faces:
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            nb[a].add(b)
            nb[b].add(a)
    v = values.copy()
    for _ in range(iters):
        nv = v.copy()
        for i in range(len(v)):
            if i not in fixed and nb[i]:
                nv[i] = 0.5 * v[i] + 0.5 * np.mean([v[j] for j in nb[i]])
        v = nv
    return v


def contour_split(edges, verts):
    """Upper and lower halves of a closed contour (MediaPipe edge list) between its two
    extreme-x vertices, each ordered by x."""
    g = collections.defaultdict(set)
    for a, b in edges:
        g[a].add(b)
        g[b].add(a)
    ids = sorted(g)
    left = min(ids, key=lambda i: verts[i, 0])
    right = max(ids, key=lambda i: verts[i, 0])
    # walk the two paths from left to right
    paths = []
    for first in sorted(g[left]):
        path, prev, cur = [left], left, first
        while cur != right:
            path.append(cur)
            nxt = [n for n in g[cur] if n != prev]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
        path.append(right)
        paths.append(path)
    paths.sort(key=lambda p: -np.mean(verts[p[1:-1], 1]))
    return paths[0], paths[1]  # upper (higher y), lower


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--landmarks-dir", required=True, help="holds london-3d.npz and utkface-3d.npz")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(os.path.join(args.out, "assets"), exist_ok=True)

    faces, regions, contours = mediapipe_topology()
    ln, lp = load_landmarks(os.path.join(args.landmarks_dir, "london-3d.npz"))
    un, up = load_landmarks(os.path.join(args.landmarks_dir, "utkface-3d.npz"))
    # utkface photos whose name ends in 9.jpg.chip.jpg (~10%) are held out for evaluation, here
    # and in the trainer's configs
    keep = [i for i, n in enumerate(un) if not n.endswith(HOLDOUT_SUFFIX)]
    un, up = [un[i] for i in keep], up[keep]
    names = ln + un
    shapes = np.concatenate([lp, up])
    log(f"{len(ln)} london + {len(un)} utkface faces, {len(faces)} triangles")

    # Alignment weights: the upper face (above the nose tip, vertex 1) steers the alignment.
    pre = shapes[0] - shapes[0].mean(0)
    w = np.where(pre[:, 1] > pre[1, 1], 1.0, 0.1)
    aligned, ref = align_all(shapes, w)
    scale = EYE_CORNER_DISTANCE_M / np.linalg.norm(ref[33] - ref[263])
    aligned *= scale

    idx = {n: i for i, n in enumerate(names)}
    neutral = [i for i, n in enumerate(ln) if n.startswith(("neutral_front_", "canada_"))]
    template = aligned[neutral].mean(0)
    faces = orient(faces, template)

    # Neither basis may move the face rigidly or scale it (the camera and the head pose do
    # that): project the similarity motions of the template out of the data first.
    gens = [np.tile(e, (N_VERTS, 1)) for e in np.eye(3)]
    gens += [np.cross(e, template) for e in np.eye(3)]
    gens.append(template - template.mean(0))
    q, _ = np.linalg.qr(np.stack([g.reshape(-1) for g in gens], 1))
    rigid_free = lambda x: x - (x @ q) @ q.T

    # Identity: PCA of the neutral faces.
    x_id = rigid_free((aligned[neutral] - template).reshape(len(neutral), -1))
    b_id, s_id, ev_id = pca(x_id, N_SHAPE)
    id_dirs = b_id * s_id[:, None]  # coefficients ~ N(0, 1)

    # Expression: smiling - neutral of the same person, and utkface without its identity part.
    # London names: {neutral,smiling}_front_<person>_<photo>.jpg
    person = lambda n: n.split("_")[2]
    neutral_of = {person(n): idx[n] for n in ln if n.startswith("neutral_front_")}
    pairs = [aligned[idx[n]] - aligned[neutral_of[person(n)]]
             for n in ln if n.startswith("smiling_front_") and person(n) in neutral_of]
    ut = (aligned[len(ln):] - template).reshape(len(un), -1)
    coef, *_ = np.linalg.lstsq(b_id.T, ut.T, rcond=None)
    resid = ut - (b_id.T @ coef).T
    resid -= resid.mean(0)
    x_exp = rigid_free(np.concatenate([np.stack(pairs).reshape(len(pairs), -1)] * 4 + [resid]))
    b_exp, s_exp, ev_exp = pca(x_exp, N_EXP)
    exp_dirs = b_exp * s_exp[:, None]
    log(f"identity: {len(neutral)} faces, {N_SHAPE} components keep "
        f"{ev_id[:N_SHAPE].sum() / ev_id.sum():.1%} of the variance; expression: {len(pairs)} pairs + "
        f"{len(un)} residuals, {N_EXP} keep {ev_exp[:N_EXP].sum() / ev_exp.sum():.1%}")

    shapedirs = np.concatenate([id_dirs, exp_dirs]).reshape(N_SHAPE + N_EXP, N_VERTS, 3).transpose(1, 2, 0)

    # Joints: root (centroid), neck (= root, unused), jaw hinge, eyes (contour centres, unused).
    lips_upper, lips_lower = [], []
    outer_u, outer_l = contour_split([e for e in contours["FACEMESH_LIPS"]], template)
    t = template
    corner_y = 0.5 * (t[61, 1] + t[291, 1])
    j_reg = np.zeros((5, N_VERTS))
    j_reg[0, :] = 1.0 / N_VERTS
    j_reg[1, :] = 1.0 / N_VERTS
    # jaw hinge: between the widest face points (234, 454), dropped by 15% of the
    # forehead-to-chin line (10 -> 152): near the ear, behind the face surface
    j_reg[2, [234, 454]] = 0.5
    j_reg[2, 152] += 0.15
    j_reg[2, 10] -= 0.15
    le = regions["left_eye"]
    re_ = regions["right_eye"]
    j_reg[3, le] = 1.0 / len(le)
    j_reg[4, re_] = 1.0 / len(re_)
    kintree = np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64)

    # Jaw skinning: 1 on the lower lip (inner and outer) and below the mouth, 0 on the upper
    # lip and above, smoothed in between.
    lips = set(regions["lips"])
    lower_lip = {v for v in lips if t[v, 1] < corner_y - 1e-4}
    upper_lip = lips - lower_lip
    face_h = t[10, 1] - t[152, 1]
    jaw = np.clip((corner_y - t[:, 1]) / (0.12 * face_h) + 0.3, 0.0, 1.0)
    jaw[list(lower_lip)] = 1.0
    jaw[list(upper_lip)] = 0.0
    jaw[[61, 291, 78, 308]] = 0.5
    # the cheeks far from the chin move less
    lateral = np.abs(t[:, 0]) / (0.5 * np.linalg.norm(t[234] - t[454]))
    jaw *= np.clip(1.3 - lateral, 0.0, 1.0)
    jaw[list(lower_lip)] = 1.0
    fixed = lips
    jaw = np.clip(smooth(jaw, faces, fixed, 6), 0.0, 1.0)
    weights = np.zeros((N_VERTS, 5))
    weights[:, 2] = jaw
    weights[:, 0] = 1.0 - jaw

    # Eyelids: move the upper lid onto the lower lid (closure 1), the skin above following.
    def eyelid(eye_edges):
        upper, lower = contour_split(eye_edges, t)
        disp = np.zeros((N_VERTS, 3))
        lx = t[lower, 0]
        order = np.argsort(lx)
        lower_sorted = np.array(lower)[order]
        target = lambda x: np.array([np.interp(x, t[lower_sorted, 0], t[lower_sorted, k]) for k in range(3)])
        gap = {}
        for v in upper[1:-1]:
            d = target(t[v, 0]) - t[v]
            disp[v] = d
            gap[v] = d
        # vertices above the upper lid within 1.5x the largest opening follow, fading out
        opening = max(np.linalg.norm(d) for d in gap.values())
        ux = np.array([t[v, 0] for v in upper[1:-1]])
        uy = np.array([t[v, 1] for v in upper[1:-1]])
        xs = t[upper, 0]
        for v in range(N_VERTS):
            if v in upper or v in lower:
                continue
            if not (xs.min() < t[v, 0] < xs.max()):
                continue
            lid_y = np.interp(t[v, 0], ux[np.argsort(ux)], uy[np.argsort(ux)])
            h = t[v, 1] - lid_y
            if 0 < h < 1.5 * opening:
                k = min(upper[1:-1], key=lambda u: abs(t[u, 0] - t[v, 0]))
                disp[v] = gap[k] * 0.6 * (1 - h / (1.5 * opening))
        return disp

    l_eyelid = eyelid(contours["FACEMESH_LEFT_EYE"])
    r_eyelid = eyelid(contours["FACEMESH_RIGHT_EYE"])
    if not l_eyelid[:, 1].any() or t[regions["left_eye"], 0].mean() < 0:
        raise SystemExit("unexpected eye sides: MediaPipe's left eye should be at +x")

    # Landmark embeddings: each landmark sits on a triangle corner (barycentric one-hot).
    corner_face = {}
    for fi, tri in enumerate(faces):
        for c, v in enumerate(tri):
            corner_face.setdefault(int(v), (fi, c))

    def embed(vs):
        fidx = np.array([corner_face[v][0] for v in vs], dtype=np.int64)
        bary = np.zeros((len(vs), 3), dtype=np.float32)
        for k, v in enumerate(vs):
            bary[k, corner_face[v][1]] = 1.0
        return fidx, bary

    # The landmark-loss set from MediaPipe's published contours (brows, eyes, nose, lips; each
    # region's vertices ascending): 116 points (SMIRK's 105 use an older, 13-point nose).
    mp105 = (regions["left_eyebrow"] + regions["right_eyebrow"] + regions["left_eye"]
             + regions["right_eye"] + regions["nose"] + regions["lips"])
    f105, b105 = embed(mp105)
    np.savez(os.path.join(args.out, "assets", "mediapipe_landmark_embedding.npz"),
             lmk_face_idx=f105, lmk_b_coords=b105, landmark_indices=np.array(mp105, dtype=np.int64))
    fs, bs = embed(FAN68[17:])
    ff, bf = embed(FAN68)
    fd, bd = embed(FAN68[:17])
    emb = {
        "static_lmk_faces_idx": fs, "static_lmk_bary_coords": bs,
        "full_lmk_faces_idx": ff, "full_lmk_bary_coords": bf,
        # the mesh has no hidden jaw line to slide along: the same 17 contour points at every yaw
        "dynamic_lmk_faces_idx": np.tile(fd, (79, 1)), "dynamic_lmk_bary_coords": np.tile(bd, (79, 1, 1)),
    }
    np.save(os.path.join(args.out, "assets", "landmark_embedding.npy"), np.array(emb, dtype=object), allow_pickle=True)
    np.save(os.path.join(args.out, "assets", "l_eyelid.npy"), l_eyelid.astype(np.float32))
    np.save(os.path.join(args.out, "assets", "r_eyelid.npy"), r_eyelid.astype(np.float32))

    # Region masks (vertex and triangle sets with SMIRK's names; regions the mesh lacks are empty).
    def tri_of(vs):
        s = set(vs)
        return np.array([i for i, tri in enumerate(faces) if all(int(v) in s for v in tri)], dtype=np.int64)

    def grow(vs, rings):
        s = set(vs)
        for _ in range(rings):
            s |= {int(v) for tri in faces if any(int(x) in s for x in tri) for v in tri}
        return sorted(s)

    all_v = list(range(N_VERTS))
    lip_v = grow(regions["lips"], 1)
    nose_v = grow(regions["nose"], 1)
    leye_v = grow(regions["left_eye"] + regions["left_eyebrow"], 2)
    reye_v = grow(regions["right_eye"] + regions["right_eyebrow"], 2)
    brow_top = max(t[regions["left_eyebrow"] + regions["right_eyebrow"], 1])
    forehead_v = [v for v in all_v if t[v, 1] > brow_top]
    vmask = {
        "face": all_v, "lips": lip_v, "nose": nose_v, "left_eye_region": leye_v,
        "right_eye_region": reye_v, "eye_region": sorted(set(leye_v) | set(reye_v)),
        "forehead": forehead_v,
        "face_clean": sorted(set(all_v) - set(lip_v) - set(nose_v)),
        "cleaner_lips": grow(regions["lips"], 0),
        "neck": [], "left_ear": [], "right_ear": [], "left_eyeball": [], "right_eyeball": [],
        "scalp": [], "boundary": [],
    }
    vmask = {k: np.array(v, dtype=np.int64) for k, v in vmask.items()}
    with open(os.path.join(args.out, "assets", "FLAME_masks.pkl"), "wb") as f:
        pickle.dump(vmask, f, protocol=4)
    tmask = {k: tri_of(v) for k, v in vmask.items()}
    np.save(os.path.join(args.out, "assets", "FLAME_masks_triangles.npy"), np.array(tmask, dtype=object), allow_pickle=True)

    np.savez(
        os.path.join(args.out, "open_face_model.npz"),
        v_template=template.astype(np.float32),
        shapedirs=shapedirs.astype(np.float32),
        posedirs=np.zeros((N_VERTS, 3, 36), dtype=np.float32),
        J_regressor=j_reg.astype(np.float32),
        weights=weights.astype(np.float32),
        kintree_table=kintree,
        f=faces.astype(np.int64),
        shape_components=np.array(N_SHAPE, dtype=np.int64),
    )
    info = {
        "vertices": N_VERTS, "triangles": int(len(faces)), "shape_components": N_SHAPE,
        "expression_components": N_EXP, "identity_faces": len(neutral), "expression_pairs": len(pairs),
        "expression_residual_faces": len(un), "metric_scale": "outer eye corners 0.095 m",
        "identity_variance_kept": float(ev_id[:N_SHAPE].sum() / ev_id.sum()),
        "expression_variance_kept": float(ev_exp[:N_EXP].sum() / ev_exp.sum()),
        # the mean smiling - neutral change in expression coefficients (what a "smile" edit adds)
        "smile_direction": [round(float(c), 4) for c in
                            (b_exp @ rigid_free(np.stack(pairs).reshape(len(pairs), -1)).mean(0)) / s_exp],
    }
    with open(os.path.join(args.out, "build_info.json"), "w") as f:
        json.dump(info, f, indent=1)
    log(json.dumps(info))


if __name__ == "__main__":
    main()
