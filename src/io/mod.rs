//! Readers for the files users have: Python pickles (FLAME `generic_model.pkl`, SMIRK assets),
//! NumPy `.npy`/`.npz`, the torch tensors pickled inside them, photos ([`image`]) and meshes out
//! ([`obj`]); the arrays a face model is made of ([`model_data`]). Everything works on byte
//! slices so that the same code runs natively and in wasm; callers read the files.

pub mod assets;
mod dtype;
pub mod flame_file;
pub mod gltf;
pub mod image;
pub mod model_data;
pub mod npy;
pub mod obj;
pub mod pickle;
pub mod torch;

pub use assets::{ASSET_FILE_NAMES, AssetFiles, check_assets, load_assets};
pub use flame_file::{FLAME_SHAPE_COMPONENTS, check_components, flame_from_arrays, load_flame};
pub use npy::{is_zip, read_npy, read_npz, write_npy, write_npz};
pub use pickle::{Value, arrays_in_dict, loads, to_ndarray};
pub use torch::read_checkpoint;

use crate::error::{Result, SmirkError};

/// An n-dimensional array in C (row-major) order, as read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

/// The elements of an [`NdArray`], in their stored type.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I8(Vec<i8>),
    I16(Vec<i16>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
    U16(Vec<u16>),
    U32(Vec<u32>),
    U64(Vec<u64>),
    Bool(Vec<bool>),
    /// Python objects of an `dtype=object` array (e.g. the dict inside `landmark_embedding.npy`).
    Object(Vec<Value>),
    /// Fixed-width strings (`<U…` unicode or `|S…` bytes, trailing NULs stripped), e.g. the
    /// `names` of a dataset's `landmarks.npz`.
    Str(Vec<String>),
}

/// Applies `$body` to the vector inside any numeric variant (binding it as `$v`).
macro_rules! numeric {
    ($data:expr, $v:ident => $body:expr, $obj:ident => $other:expr) => {
        match $data {
            ArrayData::F32($v) => $body,
            ArrayData::F64($v) => $body,
            ArrayData::I8($v) => $body,
            ArrayData::I16($v) => $body,
            ArrayData::I32($v) => $body,
            ArrayData::I64($v) => $body,
            ArrayData::U8($v) => $body,
            ArrayData::U16($v) => $body,
            ArrayData::U32($v) => $body,
            ArrayData::U64($v) => $body,
            ArrayData::Bool($v) => $body,
            ArrayData::Object($obj) => $other,
            ArrayData::Str($obj) => $other,
        }
    };
}

impl ArrayData {
    /// Number of elements.
    pub fn len(&self) -> usize {
        numeric!(self, v => v.len(), v => v.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// NumPy's name of the element type (`float32`, `int64`, `object`, ...).
    pub fn dtype_name(&self) -> &'static str {
        match self {
            ArrayData::F32(_) => "float32",
            ArrayData::F64(_) => "float64",
            ArrayData::I8(_) => "int8",
            ArrayData::I16(_) => "int16",
            ArrayData::I32(_) => "int32",
            ArrayData::I64(_) => "int64",
            ArrayData::U8(_) => "uint8",
            ArrayData::U16(_) => "uint16",
            ArrayData::U32(_) => "uint32",
            ArrayData::U64(_) => "uint64",
            ArrayData::Bool(_) => "bool",
            ArrayData::Object(_) => "object",
            ArrayData::Str(_) => "str",
        }
    }

    /// The elements at `idx` (in that order): reorders strided or Fortran-order storage.
    pub(crate) fn gather(&self, idx: &[usize]) -> ArrayData {
        macro_rules! g {
            ($var:ident, $v:expr) => {
                ArrayData::$var(idx.iter().map(|&i| $v[i].clone()).collect())
            };
        }
        match self {
            ArrayData::F32(v) => g!(F32, v),
            ArrayData::F64(v) => g!(F64, v),
            ArrayData::I8(v) => g!(I8, v),
            ArrayData::I16(v) => g!(I16, v),
            ArrayData::I32(v) => g!(I32, v),
            ArrayData::I64(v) => g!(I64, v),
            ArrayData::U8(v) => g!(U8, v),
            ArrayData::U16(v) => g!(U16, v),
            ArrayData::U32(v) => g!(U32, v),
            ArrayData::U64(v) => g!(U64, v),
            ArrayData::Bool(v) => g!(Bool, v),
            ArrayData::Object(v) => g!(Object, v),
            ArrayData::Str(v) => g!(Str, v),
        }
    }
}

/// Element conversions that never lose information silently.
trait Elem: Copy {
    fn f64(self) -> f64;
    /// The value as an integer, `None` for floats (indices must not be floats).
    fn int(self) -> Option<i128>;
}
macro_rules! elem_int {
    ($($t:ty),*) => {$(impl Elem for $t {
        fn f64(self) -> f64 { self as f64 }
        fn int(self) -> Option<i128> { Some(self as i128) }
    })*};
}
elem_int!(i8, i16, i32, i64, u8, u16, u32, u64);
impl Elem for bool {
    fn f64(self) -> f64 {
        u8::from(self) as f64
    }
    fn int(self) -> Option<i128> {
        Some(self as i128)
    }
}
impl Elem for f32 {
    fn f64(self) -> f64 {
        self as f64
    }
    fn int(self) -> Option<i128> {
        None
    }
}
impl Elem for f64 {
    fn f64(self) -> f64 {
        self
    }
    fn int(self) -> Option<i128> {
        None
    }
}

fn ints<T: Elem, U: TryFrom<i128>>(v: &[T], dtype: &str, to: &str) -> Result<Vec<U>> {
    v.iter()
        .map(|&x| {
            let i = x.int().ok_or_else(|| {
                SmirkError::Invalid(format!("array of {dtype} where integers were expected"))
            })?;
            U::try_from(i)
                .map_err(|_| SmirkError::Invalid(format!("value {i} does not fit in {to}")))
        })
        .collect()
}

impl NdArray {
    pub fn new(shape: Vec<usize>, data: ArrayData) -> Result<Self> {
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if n != Some(data.len()) {
            let n = n.map_or("overflowing".into(), |n| n.to_string());
            return Err(SmirkError::shape(
                "array",
                format!("{shape:?} ({n} elements)"),
                format!("{} elements", data.len()),
            ));
        }
        Ok(NdArray { shape, data })
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// All elements as `f32` (floats are rounded; object arrays are an error).
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        match &self.data {
            ArrayData::F32(v) => Ok(v.clone()),
            d => Ok(self
                .to_f64_inner(d)?
                .into_iter()
                .map(|x| x as f32)
                .collect()),
        }
    }

    /// All elements as `f64` (object arrays are an error).
    pub fn to_f64(&self) -> Result<Vec<f64>> {
        self.to_f64_inner(&self.data)
    }

    fn to_f64_inner(&self, d: &ArrayData) -> Result<Vec<f64>> {
        numeric!(d, v => Ok(v.iter().map(|&x| x.f64()).collect()), _o => Err(self.not_numeric()))
    }

    /// All elements as `i64`; float arrays and values out of range are errors.
    pub fn to_i64(&self) -> Result<Vec<i64>> {
        let t = self.data.dtype_name();
        numeric!(&self.data, v => ints(v, t, "int64"), _o => Err(self.not_numeric()))
    }

    /// All elements as `u32` (indices); negative, too large or float values are errors.
    pub fn to_u32(&self) -> Result<Vec<u32>> {
        let t = self.data.dtype_name();
        numeric!(&self.data, v => ints(v, t, "uint32"), _o => Err(self.not_numeric()))
    }

    /// All elements as strings (string arrays only).
    pub fn to_strings(&self) -> Result<Vec<String>> {
        match &self.data {
            ArrayData::Str(v) => Ok(v.clone()),
            d => Err(SmirkError::Invalid(format!(
                "{} array where strings were expected",
                d.dtype_name()
            ))),
        }
    }

    fn not_numeric(&self) -> SmirkError {
        SmirkError::Invalid(format!(
            "{} array where numbers were expected",
            self.data.dtype_name()
        ))
    }

    /// Reorders Fortran-order (column-major) elements of this shape into C order.
    pub(crate) fn fortran_to_c(shape: Vec<usize>, data: ArrayData) -> Result<Self> {
        let mut strides = vec![1usize; shape.len()];
        for k in 1..shape.len() {
            strides[k] = strides[k - 1] * shape[k - 1];
        }
        let idx = strided_indices(&shape, &strides, 0);
        let data = data.gather(&idx);
        NdArray::new(shape, data)
    }
}

/// Flat storage offsets of every element of `shape` in C order, for the given element strides.
/// Callers check that the largest offset is in bounds.
pub(crate) fn strided_indices(shape: &[usize], strides: &[usize], offset: usize) -> Vec<usize> {
    let n: usize = shape.iter().product();
    let mut out = Vec::with_capacity(n);
    let mut counter = vec![0usize; shape.len()];
    for _ in 0..n {
        out.push(
            offset
                + counter
                    .iter()
                    .zip(strides)
                    .map(|(c, s)| c * s)
                    .sum::<usize>(),
        );
        for k in (0..shape.len()).rev() {
            counter[k] += 1;
            if counter[k] < shape[k] {
                break;
            }
            counter[k] = 0;
        }
    }
    out
}

/// Prefixes the `what` of an error with the key it concerns (`"f: ..."`).
pub(crate) fn in_key(key: &str) -> impl Fn(SmirkError) -> SmirkError + '_ {
    move |e| match e {
        SmirkError::Format { what, msg } => SmirkError::format(format!("{key}: {what}"), msg),
        SmirkError::Shape {
            what,
            expected,
            got,
        } => SmirkError::shape(format!("{key}: {what}"), expected, got),
        SmirkError::Invalid(m) => SmirkError::Invalid(format!("{key}: {m}")),
        other => other,
    }
}

/// Where `part` (a slice borrowed from `whole`, e.g. a safetensors view's data) lies in `whole`.
pub(crate) fn range_in(whole: &[u8], part: &[u8]) -> std::ops::Range<usize> {
    let start = (part.as_ptr() as usize)
        .checked_sub(whole.as_ptr() as usize)
        .filter(|s| s + part.len() <= whole.len())
        .expect("range_in: the part is not inside the whole");
    start..start + part.len()
}

/// File-system edges for native callers (CLI, tests): read files, then hand bytes to the core.
#[cfg(not(target_arch = "wasm32"))]
pub mod fs {
    use std::collections::BTreeMap;
    use std::path::Path;

    use super::{ASSET_FILE_NAMES, AssetFiles, load_assets};
    use crate::error::{Result, SmirkError};
    use crate::io::model_data::SmirkAssets;

    /// Read a whole file, with the path in the error.
    pub fn read(path: &Path) -> Result<Vec<u8>> {
        std::fs::read(path).map_err(|source| SmirkError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Write a whole file, with the path in the error.
    pub fn write(path: &Path, bytes: &[u8]) -> Result<()> {
        std::fs::write(path, bytes).map_err(|source| SmirkError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// The bytes of those of the six SMIRK asset files ([`ASSET_FILE_NAMES`]) that exist
    /// under `dir` (the official repository's `assets/` layout), by name.
    pub fn read_asset_files(dir: &Path) -> Result<BTreeMap<String, Vec<u8>>> {
        ASSET_FILE_NAMES
            .iter()
            .map(|n| dir.join(n))
            .filter(|p| p.is_file())
            .map(|p| {
                let name = p.file_name().unwrap_or_default().to_string_lossy().into();
                Ok((name, read(&p)?))
            })
            .collect()
    }

    /// The SMIRK assets under `dir`, loaded for a model of `num_vertices` vertices.
    pub fn assets_from_dir(dir: &Path, num_vertices: usize) -> Result<SmirkAssets> {
        let files = read_asset_files(dir)?;
        let what = format!("assets directory {}", dir.display());
        let named = AssetFiles::from_named(&what, |n| files.get(n).map(Vec::as_slice))?;
        load_assets(&named, num_vertices)
    }
}
