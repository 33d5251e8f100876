#!/usr/bin/env python3
"""MediaPipe face-mesh landmarks for a folder of photos, in the layout smirk-trainer reads.

Writes FOLDER/landmarks.npz with `names` (file names, in order) and `landmarks`
(N x 478 x 2, float32, photo pixels) — the layout of ../shared/data — using MediaPipe's legacy
`solutions.face_mesh` with refine_landmarks=True (468 mesh points + 10 iris points), whose model
ships inside the wheel and runs offline. Photos where no face is found are left out (listed).

    python3 -m venv .venv && .venv/bin/pip install "mediapipe==0.10.21" "numpy<2" pillow
    .venv/bin/python native-trainer/scripts/prepare_landmarks.py path/to/folder [--images-subdir images]

Then point a `[[data.train]]` entry at the folder.

`--3d` keeps MediaPipe's depth too (N x 478 x 3: x, y in photo pixels, z in the same pixel
scale, MediaPipe's relative depth times the image width); `--out` writes elsewhere than
FOLDER/landmarks.npz (the open face model's builder reads 3D landmarks of ../shared/data this way
without writing into it).
"""
import argparse
import os
import sys

import numpy as np
from PIL import Image


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--images-subdir", default="images", help="where the photos are, under FOLDER")
    ap.add_argument("--3d", dest="three_d", action="store_true", help="keep depth: N x 478 x 3")
    ap.add_argument("--out", help="output .npz (default FOLDER/landmarks.npz)")
    args = ap.parse_args()
    import mediapipe as mp  # imported late so --help works without it

    img_dir = os.path.join(args.folder, args.images_subdir)
    names = sorted(n for n in os.listdir(img_dir) if n.lower().endswith((".png", ".jpg", ".jpeg", ".webp", ".bmp")))
    if not names:
        sys.exit(f"error: no photos in {img_dir}")
    kept, points, missed = [], [], []
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True) as fm:
        for i, name in enumerate(names):
            rgb = np.asarray(Image.open(os.path.join(img_dir, name)).convert("RGB"))
            res = fm.process(rgb)
            if not res.multi_face_landmarks:
                missed.append(name)
                continue
            h, w = rgb.shape[:2]
            lm = res.multi_face_landmarks[0].landmark
            if args.three_d:
                points.append(np.array([[p.x * w, p.y * h, p.z * w] for p in lm], dtype=np.float32))
            else:
                points.append(np.array([[p.x * w, p.y * h] for p in lm], dtype=np.float32))
            kept.append(name)
            if (i + 1) % 100 == 0:
                print(f"{i + 1}/{len(names)}", file=sys.stderr)
    out = args.out or os.path.join(args.folder, "landmarks.npz")
    dims = 3 if args.three_d else 2
    np.savez(out, names=np.array(kept), landmarks=np.stack(points) if points else np.zeros((0, 478, dims), np.float32))
    print(f"wrote {out}: {len(kept)} faces, {len(missed)} photos without a face" + (f" ({', '.join(missed[:10])}...)" if missed else ""))


if __name__ == "__main__":
    main()
