//! Seeds from the real files (`../shared`, `assets/smirk-open.bundle`), read at run time and
//! cut down where they are large — a fuzzer spends its time in proportion to input size, so a
//! 20 MB checkpoint becomes its first tensors, a 5023-vertex model a consistent 8-vertex one,
//! a photo a few small re-encodings beside its own bytes.

use std::io::Read;
use std::path::{Path, PathBuf};

use smirk::io::model_data::FlameData;
use smirk::io::{ArrayData, NdArray, read_npy, write_npy};
use smirk::model::bundle::Bundle;
use smirk::model::flame::FlameConfig;

use super::made::{checkpoint, encode_all, zip};
use super::pickler::{Pickler, item_ends};
use super::{Seed, cap_prefix};

pub struct Real<'a> {
    pub shared: Option<&'a Path>,
    pub repo: &'a Path,
    pub cap: usize,
}

fn read(p: &Path) -> Option<Vec<u8>> {
    std::fs::read(p).ok()
}

fn label(p: &Path) -> String {
    p.file_name().unwrap_or_default().to_string_lossy().into()
}

/// Members of a zip archive, in order: name, bytes, whether deflated.
pub fn members(bytes: &[u8]) -> Vec<(String, Vec<u8>, bool)> {
    let Ok(mut z) = zip::ZipArchive::new(std::io::Cursor::new(bytes)) else {
        return vec![];
    };
    (0..z.len())
        .filter_map(|i| {
            let mut f = z.by_index(i).ok()?;
            let name = f.name().ok()?.into_owned();
            let deflated = f.compression() == zip::CompressionMethod::Deflated;
            let mut b = Vec::new();
            f.read_to_end(&mut b).ok()?;
            Some((name, b, deflated))
        })
        .collect()
}

/// The first `n` entries along the first axis of an array.
fn head(a: &NdArray, n: usize) -> Option<NdArray> {
    let rows = *a.shape.first()?;
    let n = n.min(rows);
    let per: usize = a.shape[1..].iter().product();
    let k = n * per;
    macro_rules! cut {
        ($($v:ident),*) => {
            match &a.data {
                $(ArrayData::$v(d) => ArrayData::$v(d[..k].to_vec()),)*
            }
        };
    }
    let data = cut!(
        F32, F64, I8, I16, I32, I64, U8, U16, U32, U64, Bool, Object, Str
    );
    let mut shape = a.shape.clone();
    shape[0] = n;
    NdArray::new(shape, data).ok()
}

/// A `.npy` within `cap`: as it is, or (numeric) its first rows with the real header's text
/// otherwise kept; an object array that is too large, cut short.
fn small_npy(bytes: &[u8], cap: usize) -> Vec<u8> {
    if bytes.len() <= cap {
        return bytes.to_vec();
    }
    let Some(a) = read_npy(bytes)
        .ok()
        .filter(|a| !matches!(a.data, ArrayData::Object(_)))
    else {
        return cap_prefix(bytes, cap);
    };
    let per_row = bytes.len() / a.shape.first().copied().unwrap_or(1).max(1);
    let rows = (cap / 2 / per_row.max(1)).max(1);
    head(&a, rows)
        .and_then(|h| write_npy(&h).ok())
        .map(|b| cap_prefix(&b, cap))
        .unwrap_or_else(|| cap_prefix(bytes, cap))
}

/// An `.npz` rebuilt within `cap`: its members cut down, same names and compression.
fn small_npz(bytes: &[u8], cap: usize) -> Vec<u8> {
    if bytes.len() <= cap {
        return bytes.to_vec();
    }
    let ms = members(bytes);
    let each = cap / ms.len().max(1);
    let deflate = ms.iter().any(|m| m.2);
    let small: Vec<(String, Vec<u8>)> = ms
        .iter()
        .map(|(n, b, _)| (n.clone(), small_npy(b, each)))
        .collect();
    zip(&small, deflate)
}

impl Real<'_> {
    fn shared(&self, rel: &str) -> Option<PathBuf> {
        self.shared.map(|s| s.join(rel)).filter(|p| p.exists())
    }

    fn npz_files(&self) -> Vec<PathBuf> {
        let mut out = vec![];
        for rel in ["reference", "assets/smirk"] {
            out.extend(self.glob(rel, ".npz"));
        }
        for d in ["expressions", "london", "utkface", "wild"] {
            out.extend(self.glob(&format!("data/{d}"), ".npz"));
        }
        out
    }

    fn glob(&self, rel: &str, ext: &str) -> Vec<PathBuf> {
        let Some(dir) = self.shared(rel) else {
            return vec![];
        };
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().ends_with(ext))
            .collect();
        v.sort();
        v
    }

    pub fn npy(&self) -> Vec<Seed> {
        let mut out = vec![];
        for p in self.glob("assets/smirk", ".npy") {
            if let Some(b) = read(&p) {
                out.push(Seed::new(label(&p), small_npy(&b, self.cap)));
            }
        }
        for p in self.npz_files() {
            for (name, b, _) in read(&p).map(|b| members(&b)).unwrap_or_default() {
                let s = small_npy(&b, self.cap.min(8 << 10));
                out.push(Seed::new(format!("{}:{name}", label(&p)), s));
            }
        }
        out
    }

    pub fn npz(&self) -> Vec<Seed> {
        let files = self.npz_files();
        files
            .iter()
            .filter_map(|p| Some(Seed::new(label(p), small_npz(&read(p)?, self.cap))))
            .collect()
    }

    /// Real pickles: as they are when small, cut to their first dict items when not; the
    /// pickle payloads of the object `.npy` assets; a checkpoint's `data.pkl`.
    pub fn pickle(&self) -> Vec<Seed> {
        let mut out = vec![];
        let mut add = |name: String, b: &[u8]| out.push(Seed::new(name, self.cut_pickle(b)));
        for p in self.glob("assets/smirk", ".pkl") {
            if let Some(b) = read(&p) {
                add(label(&p), &b);
            }
        }
        for p in self.glob("assets/smirk", ".npy") {
            let b = read(&p).unwrap_or_default();
            if let Some(at) = b.windows(2).position(|w| w == [0x80, 0x02]).filter(|_| {
                b.get(..128)
                    .is_some_and(|h| h.windows(2).any(|w| w == b"|O"))
            }) {
                add(format!("{} pickle", label(&p)), &b[at..]);
            }
        }
        if let Some(p) = self.shared("reference/smirk_random.pt") {
            let ms = read(&p).map(|b| members(&b)).unwrap_or_default();
            if let Some((_, pkl, _)) = ms.iter().find(|m| m.0.ends_with("data.pkl")) {
                add("smirk_random.pt data.pkl".into(), pkl);
            }
        }
        if let Some(p) = self.shared("reference/flame_synthetic_py2.pkl") {
            out.extend(read(&p).map(|b| Seed::new(label(&p), cap_prefix(&b, self.cap))));
        }
        out
    }

    /// The first items of a pickled dict that fit in `cap`, closed with SETITEMS and STOP.
    fn cut_pickle(&self, b: &[u8]) -> Vec<u8> {
        if b.len() <= self.cap {
            return b.to_vec();
        }
        match item_ends(b)
            .into_iter()
            .take_while(|&e| e + 2 <= self.cap)
            .last()
        {
            Some(end) => [&b[..end], b"u."].concat(),
            None => cap_prefix(b, self.cap),
        }
    }

    /// The real checkpoint cut to its first tensors (its own `data.pkl` prefix and member
    /// names, the storages those tensors use).
    pub fn torch(&self) -> Vec<Seed> {
        let Some(p) = self.shared("reference/smirk_random.pt") else {
            return vec![];
        };
        let ms = read(&p).map(|b| members(&b)).unwrap_or_default();
        let Some((pkl_name, pkl, _)) = ms.iter().find(|m| m.0.ends_with("data.pkl")) else {
            return vec![];
        };
        let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];
        let storage = |i: usize| ms.iter().find(|m| m.0 == format!("{prefix}data/{i}"));
        let mut out = vec![];
        for want in [1usize, 3, 8] {
            let ends = item_ends(pkl);
            let Some(&end) = ends.get(want - 1) else {
                continue;
            };
            let cut = [&pkl[..end], b"u."].concat();
            let mut m = vec![(pkl_name.clone(), cut)];
            for (name, b, _) in ms
                .iter()
                .filter(|m| !m.0.contains("/data/") && &m.0 != pkl_name)
            {
                m.push((name.clone(), b.clone()));
            }
            let mut size = m.iter().map(|x| x.1.len()).sum::<usize>();
            for i in 0..want {
                let Some((name, b, _)) = storage(i) else {
                    break;
                };
                size += b.len();
                m.push((name.clone(), b.clone()));
            }
            if size <= self.cap {
                out.push(Seed::new(
                    format!("smirk_random.pt first {want}"),
                    zip(&m, false),
                ));
            }
        }
        if let Some(tiny) = self.tiny_flame_pt(&ms) {
            out.push(tiny);
        }
        out
    }

    /// The real checkpoint's byteorder and version files around a made state dict.
    fn tiny_flame_pt(&self, ms: &[(String, Vec<u8>, bool)]) -> Option<Seed> {
        let first = ms.iter().find(|m| m.0.ends_with("/data/0"))?;
        let n = first.1.len() / 4;
        let pkl = Pickler::state_dict(&[("encoder.w", "FloatStorage", n, 0, &[n], &[1])]);
        Some(Seed::new(
            "smirk_random.pt storage 0",
            checkpoint(pkl, vec![first.1.clone()], false),
        ))
    }

    /// The open bundle shrunk to 8 vertices (its manifest's provenance, storage, network
    /// config and image sizes kept) — and its own first bytes (the safetensors header).
    pub fn bundle(&self) -> Vec<Seed> {
        let p = self.repo.join("assets/smirk-open.bundle");
        let Some(bytes) = read(&p) else {
            return vec![];
        };
        let mut out = vec![Seed::new(
            "smirk-open.bundle head",
            cap_prefix(&bytes, self.cap),
        )];
        if let Ok(b) = Bundle::from_bytes(&bytes) {
            out.push(Seed::new("smirk-open.bundle shrunk", shrink_bundle(&b)));
        }
        out
    }

    /// FLAME models: the synthetic reference model (npz) and the open bundle's, shrunk
    /// consistently, in both file forms; the reference npz repacked small as it is; the
    /// reference pickle's first items.
    pub fn flame(&self) -> Vec<Seed> {
        let mut out = vec![];
        if let Some(p) = self.shared("reference/flame_synthetic.npz") {
            let b = read(&p).unwrap_or_default();
            if let Ok(f) = smirk::io::load_flame(&b) {
                out.extend(flame_files("flame_synthetic shrunk", &shrink_flame(&f, 8)));
            }
            out.push(Seed::new(label(&p), small_npz(&b, self.cap)));
        }
        let bundle = read(&self.repo.join("assets/smirk-open.bundle"));
        if let Some(b) = bundle.and_then(|b| Bundle::from_bytes(&b).ok()) {
            out.extend(flame_files(
                "smirk-open.bundle flame",
                &shrink_flame(&b.flame, 8),
            ));
        }
        if let Some(p) = self.shared("reference/flame_synthetic_py2.pkl") {
            out.extend(read(&p).map(|b| Seed::new(label(&p), self.cut_pickle(&b))));
        }
        out
    }

    /// The smallest real photos as they are, and a few re-encoded small in every format.
    pub fn image(&self) -> Vec<Seed> {
        let mut photos: Vec<(u64, PathBuf)> = vec![];
        for d in ["expressions", "london", "utkface", "wild"] {
            for p in self.glob(&format!("data/{d}/images"), ".jpg") {
                let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(u64::MAX);
                photos.push((len, p));
            }
        }
        photos.extend(
            self.glob("assets/smirk/samples", ".png")
                .into_iter()
                .map(|p| (std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0), p)),
        );
        photos.sort();
        let mut out = vec![];
        for (_, p) in photos.iter().take(12) {
            out.extend(read(p).map(|b| Seed::new(label(p), cap_prefix(&b, self.cap))));
        }
        // One photo of each set (and the samples), small in every format.
        let mut seen = std::collections::BTreeSet::new();
        for (_, p) in &photos {
            let set = p.parent().map(Path::to_path_buf).unwrap_or_default();
            if !seen.insert(set) {
                continue;
            }
            let Some(img) = read(p).and_then(|b| image::load_from_memory(&b).ok()) else {
                continue;
            };
            out.push(Seed::new(
                format!("{} head", label(p)),
                read(p).unwrap()[..].iter().take(2048).copied().collect(),
            ));
            let small = img.thumbnail(12, 12);
            out.extend(encode_all(&format!("{} small", label(p)), &small));
            out.extend(encode_all(
                &format!("{} small rgba", label(p)),
                &image::DynamicImage::ImageRgba8(small.to_rgba8()),
            ));
        }
        out.retain(|s| !s.bytes.is_empty());
        out
    }

    /// JSON the project reads: the open bundle's manifest, the reference key list.
    pub fn params(&self) -> Vec<Seed> {
        let mut out = vec![];
        if let Some(p) = self.shared("reference/generator_full_keys.json") {
            out.extend(read(&p).map(|b| Seed::new(label(&p), cap_prefix(&b, self.cap))));
        }
        let bundle = read(&self.repo.join("assets/smirk-open.bundle"));
        if let Some(m) = bundle.and_then(|b| Bundle::read_manifest(&b).ok()) {
            out.push(Seed::new(
                "smirk-open.bundle manifest",
                serde_json::to_vec(&m).unwrap(),
            ));
        }
        out
    }
}

/// The first `v` vertices of a model, consistent: the faces among them, two shape and one
/// expression components, every joint.
pub fn shrink_flame(f: &FlameData, v: usize) -> FlameData {
    let (j, k_all) = (f.num_joints, f.shape_total + f.exp_total);
    let (ks, ke) = (f.shape_total.min(2), f.exp_total.min(1));
    let comps: Vec<usize> = (0..ks).chain(f.shape_total..f.shape_total + ke).collect();
    let mut flame = f.clone();
    flame.num_vertices = v;
    flame.v_template.truncate(v * 3);
    flame.shapedirs = (0..v * 3)
        .flat_map(|r| comps.iter().map(move |&c| (r, c)))
        .map(|(r, c)| f.shapedirs[r * k_all + c])
        .collect();
    flame.shape_total = ks;
    flame.exp_total = ke;
    flame.posedirs.truncate(v * 3 * 9 * (j - 1));
    flame.j_regressor = (0..j)
        .flat_map(|r| f.j_regressor[r * f.num_vertices..][..v].to_vec())
        .collect();
    flame.weights.truncate(v * j);
    flame.faces.retain(|t| t.iter().all(|&i| (i as usize) < v));
    if flame.faces.is_empty() {
        flame.faces = vec![[0, 1, 2]];
    }
    flame
}

/// A bundle shrunk by [`shrink_flame`], its assets remapped to match. Bundle::new recomputes
/// the manifest's sizes; the rest of it is kept.
fn shrink(b: &Bundle, v: usize) -> Bundle {
    let flame = shrink_flame(&b.flame, v);
    let nf = flame.faces.len() as u32;
    let mut a = b.assets.clone();
    a.l_eyelid.truncate(v * 3);
    a.r_eyelid.truncate(v * 3);
    for e in [
        &mut a.mediapipe,
        &mut a.fan_static,
        &mut a.fan_dynamic,
        &mut a.fan_full,
    ] {
        e.faces.truncate(4);
        e.faces.iter_mut().for_each(|t| *t %= nf);
        e.bary.truncate(4);
    }
    a.mediapipe_indices.truncate(4);
    for m in a.vertex_masks.values_mut() {
        m.retain(|&i| (i as usize) < v);
    }
    for m in a.triangle_masks.values_mut() {
        m.retain(|&i| i < nf);
    }
    let m = &b.manifest;
    let prov = (m.model.clone(), m.assets.clone(), m.weights.clone());
    let config = FlameConfig {
        n_shape: flame.shape_total,
        n_exp: flame.exp_total,
    };
    let mut out = Bundle::new(flame, a, None, m.storage, prov, config).expect("a shrunk bundle");
    out.manifest.networks = m.networks;
    out.manifest.weights = m.weights.clone();
    out.manifest.image_size = m.image_size;
    out.manifest.pose_shape_image_size = m.pose_shape_image_size;
    out.manifest.notes = m.notes.clone();
    out.weights = b.weights.as_ref().map(|w| w[..w.len().min(64)].to_vec());
    out
}

fn shrink_bundle(b: &Bundle) -> Vec<u8> {
    shrink(b, 8).to_bytes().expect("a shrunk bundle serialises")
}

/// A model as the FLAME files hold it: npz and (Python 2 style) pickle.
fn flame_files(name: &str, f: &FlameData) -> Vec<Seed> {
    let (v, j) = (f.num_vertices, f.num_joints);
    let k = f.shape_total + f.exp_total;
    let a = |shape: Vec<usize>, d: &[f32]| {
        NdArray::new(shape, ArrayData::F64(d.iter().map(|&x| x as f64).collect())).unwrap()
    };
    let faces: Vec<u32> = f.faces.iter().flatten().copied().collect();
    let parents: Vec<i64> = f.parents.iter().copied().chain(0..j as i64).collect();
    let arrays = [
        ("v_template", a(vec![v, 3], &f.v_template)),
        ("shapedirs", a(vec![v, 3, k], &f.shapedirs)),
        ("posedirs", a(vec![v, 3, 9 * (j - 1)], &f.posedirs)),
        ("J_regressor", a(vec![j, v], &f.j_regressor)),
        ("weights", a(vec![v, j], &f.weights)),
        (
            "f",
            NdArray::new(vec![f.faces.len(), 3], ArrayData::U32(faces)).unwrap(),
        ),
        (
            "kintree_table",
            NdArray::new(vec![2, j], ArrayData::I64(parents)).unwrap(),
        ),
    ];
    let refs: Vec<(&str, &NdArray)> = arrays.iter().map(|(k, v)| (*k, v)).collect();
    vec![
        Seed::new(format!("{name}.npz"), smirk::io::write_npz(&refs).unwrap()),
        Seed::new(format!("{name}.pkl"), Pickler::array_dict(&refs)),
    ]
}
