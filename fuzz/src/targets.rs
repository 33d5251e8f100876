//! The fuzz targets: each feeds one input to a loader of the library and reduces what came
//! back to an outcome class (which error, or which kind of success), the feedback that grows
//! the corpus.

use smirk::error::SmirkError;
use smirk::io::image::{RgbImage, decode_rgba8};
use smirk::io::{arrays_in_dict, load_flame, loads, read_checkpoint, read_npy, read_npz};
use smirk::model::bundle::Bundle;
use smirk::params::FaceParams;
use smirk::pipeline::Summary;

use crate::structure::Structure;

/// A loader under test, with the tokens of its format for the mutator, how its inputs are
/// laid out, and the tokens of what its containers hold.
pub struct Target {
    pub name: &'static str,
    pub about: &'static str,
    pub run: fn(&[u8]) -> Outcome,
    pub dictionary: &'static [&'static [u8]],
    pub structure: Structure,
    pub inner: &'static [&'static [u8]],
}

/// What an input did: `Ok` with a short description of what it gave, or the error's message.
pub enum Outcome {
    Ok(String),
    Err(SmirkError),
}

impl Outcome {
    fn of<T>(r: smirk::error::Result<T>, ok: impl FnOnce(&T) -> String) -> Self {
        match r {
            Ok(v) => Outcome::Ok(ok(&v)),
            Err(e) => Outcome::Err(e),
        }
    }

    /// The outcome's first words (of an error, its last two `: ` parts, without the keys
    /// that prefix them), with quoted text and every word that is not a plain word of letters
    /// blanked:
    /// inputs that differ only in a key, a count, an offset or a quoted value land in the
    /// same class.
    pub fn class(&self) -> String {
        let s = match self {
            Outcome::Ok(s) => format!("ok {s}"),
            Outcome::Err(e) => format!("err {e}"),
        };
        // Quoted text (often the input's own bytes) counts as one blank word.
        let (mut unquoted, mut quote, mut escaped) = (String::new(), None, false);
        for c in s.chars() {
            match quote {
                Some(_) if escaped => escaped = false,
                Some(_) if c == '\\' => escaped = true,
                Some(q) if c == q => quote = None,
                Some(_) => {}
                None if c == '"' || c == '\'' || c == '`' => {
                    quote = Some(c);
                    unquoted.push_str(" # ");
                }
                None => unquoted.push(c),
            }
        }
        let parts: Vec<&str> = unquoted.split(": ").collect();
        let tail = parts[parts.len().saturating_sub(2)..].join(" ");
        let kind = s.split(' ').next().unwrap_or("");
        let mut words: Vec<&str> = if tail.starts_with(kind) {
            vec![]
        } else {
            vec![kind]
        };
        for w in tail.split_whitespace() {
            let w = w.trim_end_matches([':', ',', ';']);
            let plain = |c: char| c.is_ascii_alphabetic() || c == '_' || c == '-';
            let w = if w.len() <= 20 && w.chars().all(plain) {
                w
            } else {
                "#"
            };
            if w != "#" || words.last() != Some(&"#") {
                words.push(w);
            }
            if words.len() == 5 {
                break;
            }
        }
        words.join(" ")
    }
}

const PICKLE_TOKENS: &[&[u8]] = &[
    b"\x80\x02",
    b"\x80\x05\x95",
    b"cnumpy.core.multiarray\n_reconstruct\n",
    b"cnumpy\nndarray\n",
    b"cnumpy\ndtype\n",
    b"c__builtin__\nset\n",
    b"c__builtin__\nbytearray\n",
    b"c_codecs\nencode\n",
    b"ccollections\nOrderedDict\n",
    b"ctorch._utils\n_rebuild_tensor_v2\n",
    b"ctorch\nFloatStorage\n",
    b"cscipy.sparse.csc\ncsc_matrix\n",
    b"cchumpy.ch\nCh\n",
    b"X\x04\x00\x00\x00data",
    b"X\x02\x00\x00\x00f8",
    b"U\x02<f",
    b"(",
    b"t",
    b"b",
    b"R",
    b"2",
    b"q\x00",
    b"h\x00",
    b"\x94",
    b"\x93",
    b"}",
    b"]",
    b"u",
    b"e",
    b"\x85",
    b"\x86",
    b"L99999999999999999999L\n",
    b"S'\\x41'\n",
    b"Vab\\u1234\n",
    b".",
];

const NPY_TOKENS: &[&[u8]] = &[
    b"\x93NUMPY\x01\x00",
    b"\x93NUMPY\x02\x00",
    b"{'descr': '",
    b"'fortran_order': True, ",
    b"'fortran_order': False, ",
    b"'shape': (",
    b"<f4",
    b"<f8",
    b">i8",
    b"|b1",
    b"|O",
    b"<U",
    b"|S",
    b"(0,)",
    b"(3, 0)",
    b"()",
    b"-1",
    b"99999999999999999999",
    b"}",
];

const ZIP_TOKENS: &[&[u8]] = &[
    b"PK\x03\x04",
    b"PK\x01\x02",
    b"PK\x05\x06",
    b"PK\x06\x06",
    b"PK\x06\x07",
    b"PK\x07\x08",
    b"\x14\x00",
    b"\x08\x00",
    b"\xff\xff\xff\xff",
    b".npy",
    b"archive/data.pkl",
    b"archive/data/0",
    b"archive/byteorder",
    b"big",
];

const BUNDLE_TOKENS: &[&[u8]] = &[
    b"\"dtype\":\"F16\"",
    b"\"dtype\":\"U32\"",
    b"\"dtype\":\"U8\"",
    b"\"shape\":[",
    b"\"data_offsets\":[",
    b"\"__metadata__\":",
    b"\"smirk.manifest\":",
    b"\\\"version\\\":2",
    b"\\\"num_vertices\\\":",
    b"\\\"image_size\\\":",
    b"\\\"pose_shape_image_size\\\":",
    b"flame.faces",
    b"weights",
    b"18446744073709551615",
    b"4294967296",
    b"-1",
    b"null",
];

const IMAGE_TOKENS: &[&[u8]] = &[
    b"\x89PNG\r\n\x1a\n",
    b"IHDR",
    b"IDAT",
    b"IEND",
    b"PLTE",
    b"tRNS",
    b"acTL",
    b"fcTL",
    b"\xff\xd8\xff",
    b"\xff\xc0",
    b"\xff\xc2",
    b"\xff\xc4",
    b"\xff\xda",
    b"\xff\xdb",
    b"\xff\xdd",
    b"RIFF",
    b"WEBPVP8 ",
    b"VP8L",
    b"VP8X",
    b"ALPH",
    b"BM",
    b"\x28\x00\x00\x00",
    b"\x7c\x00\x00\x00",
];

const JSON_TOKENS: &[&[u8]] = &[
    b"\"shape\":",
    b"\"expression\":",
    b"\"pose\":",
    b"\"jaw\":",
    b"\"eyelid\":",
    b"\"cam\":",
    b"\"crop_transform\":",
    b"\"image_size\":",
    b"\"landmarks_mp_image\":",
    b"\"landmarks_mp_indices\":",
    b"\"hull_points\":",
    b"\"expression.3\":",
    b"[1e39,",
    b"-0.0",
    b"1e-400",
    b"null",
    b"NaN",
    b"[[[[[[[[",
    b"18446744073709551616",
    b"\\ud800",
];

pub const TARGETS: &[Target] = &[
    Target {
        name: "pickle",
        about: "io::pickle::loads, then io::pickle::arrays_in_dict on what it gives",
        run: pickle,
        dictionary: PICKLE_TOKENS,
        structure: Structure::Bytes,
        inner: PICKLE_TOKENS,
    },
    Target {
        name: "npy",
        about: "io::npy::read_npy",
        run: |b| {
            Outcome::of(read_npy(b), |a| {
                format!("{} {}d", a.data.dtype_name(), a.shape.len())
            })
        },
        dictionary: NPY_TOKENS,
        structure: Structure::Bytes,
        inner: PICKLE_TOKENS,
    },
    Target {
        name: "npz",
        about: "io::npy::read_npz",
        run: |b| Outcome::of(read_npz(b), |m| format!("{} arrays", m.len())),
        dictionary: ZIP_TOKENS,
        structure: Structure::Zip,
        inner: NPY_TOKENS,
    },
    Target {
        name: "torch",
        about: "io::torch::read_checkpoint (zip torch.save archives)",
        run: |b| Outcome::of(read_checkpoint(b), |m| format!("{} tensors", m.len())),
        dictionary: ZIP_TOKENS,
        structure: Structure::Zip,
        inner: PICKLE_TOKENS,
    },
    Target {
        name: "flame",
        about: "io::flame_file::load_flame (a FLAME pickle or npz)",
        run: |b| Outcome::of(load_flame(b), |f| format!("{} joints", f.num_joints)),
        dictionary: PICKLE_TOKENS,
        structure: Structure::Zip,
        inner: NPY_TOKENS,
    },
    Target {
        name: "bundle",
        about: "model::bundle::Bundle::read_manifest and Bundle::from_bytes",
        run: bundle,
        dictionary: BUNDLE_TOKENS,
        structure: Structure::Safetensors,
        inner: BUNDLE_TOKENS,
    },
    Target {
        name: "image",
        about: "io::image::decode_rgba8 and RgbImage::decode (PNG, JPEG, WebP, BMP)",
        run: image,
        dictionary: IMAGE_TOKENS,
        structure: Structure::Png,
        inner: IMAGE_TOKENS,
    },
    Target {
        name: "params",
        about: "params.json: Summary and FaceParams from JSON, validate, apply_changes_json, apply_edits",
        run: params,
        dictionary: JSON_TOKENS,
        structure: Structure::Bytes,
        inner: JSON_TOKENS,
    },
];

pub fn find(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

fn pickle(b: &[u8]) -> Outcome {
    let v = match loads(b) {
        Ok(v) => v,
        Err(e) => return Outcome::Err(e),
    };
    Outcome::of(arrays_in_dict(&v), |m| format!("{} arrays", m.len()))
}

fn bundle(b: &[u8]) -> Outcome {
    if let Err(e) = Bundle::read_manifest(b) {
        return Outcome::Err(e);
    }
    Outcome::of(Bundle::from_bytes(b), |b| {
        format!("weights {}", b.weights.is_some())
    })
}

fn image(b: &[u8]) -> Outcome {
    match decode_rgba8(b) {
        Ok((px, w, h)) => {
            assert_eq!(
                px.len(),
                w * h * 4,
                "decode_rgba8: {w}x{h} with {} bytes",
                px.len()
            );
            // The float path shares the header checks; decode it where the bytes one worked.
            let rgb = RgbImage::decode(b).expect("RgbImage::decode fails where decode_rgba8 works");
            assert_eq!((rgb.width, rgb.height), (w, h));
            Outcome::Ok(format!("{}", b.first().copied().unwrap_or(0)))
        }
        Err(e) => Outcome::Err(e),
    }
}

fn params(b: &[u8]) -> Outcome {
    let summary = serde_json::from_slice::<Summary>(b);
    let text = String::from_utf8_lossy(b);
    let mut p = match serde_json::from_slice::<FaceParams>(b) {
        Ok(p) => p,
        Err(e) => {
            let mut base = default_params();
            // The same bytes as the changes of an edit, and as a `--set` spec.
            let changed = base.apply_changes_json(&text).map(|_| "changes");
            let edited = base.apply_edits(&text).map(|_| "edits");
            return match (summary, changed.or(edited)) {
                (Ok(_), _) => Outcome::Ok("summary".into()),
                (_, Ok(k)) => Outcome::Ok(k.into()),
                (Err(_), Err(e2)) => Outcome::Err(SmirkError::Invalid(format!("{e} / {e2}"))),
            };
        }
    };
    let valid = p.validate();
    let _ = p.apply_changes_json(&text);
    let _ = FaceParams::mean(&[p.clone(), p.clone()]);
    Outcome::of(valid, |_| format!("params summary {}", summary.is_ok()))
}

fn default_params() -> FaceParams {
    FaceParams {
        shape: vec![0.0; 300],
        expression: vec![0.0; 50],
        pose: vec![0.0; 3],
        jaw: vec![0.0; 3],
        eyelid: vec![0.0; 2],
        cam: vec![5.0, 0.0, 0.0],
    }
}
