//! NumPy arrays, SciPy sparse matrices and torch tensors rebuilt from their pickled form.

use super::*;

pub(crate) fn bad(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("array", msg)
}

pub(crate) fn np_module(module: &str, sub: &str) -> bool {
    module
        .strip_prefix("numpy.core.")
        .or_else(|| module.strip_prefix("numpy._core."))
        == Some(sub)
}

/// Most elements that arrays built from a smaller representation (sparse matrices densified,
/// broadcast tensor views) may add up to in one file: 2^22 (32 MiB of f64; FLAME's sparse
/// regressor is 25 115), so that corrupt shapes — or many small entries each expanding to the
/// limit — fail instead of exhausting memory and time.
pub(crate) const MAX_DENSE: usize = 1 << 22;

/// Takes `n` expanded elements out of a file's [`MAX_DENSE`] allowance.
pub(crate) fn expand(dense_left: &mut usize, n: usize, what: &str) -> Result<()> {
    *dense_left = dense_left.checked_sub(n).ok_or_else(|| {
        bad(format!(
            "{what} of {n} elements: over the {MAX_DENSE} elements that sparse and broadcast arrays may expand to in one file"
        ))
    })?;
    Ok(())
}

/// Whether `v` is one of the objects [`to_ndarray`] understands.
pub fn is_array_like(v: &Value) -> bool {
    let Some((m, n)) = v.as_object().and_then(|o| o.callable.global()) else {
        return false;
    };
    (np_module(m, "multiarray") && matches!(n, "_reconstruct" | "scalar"))
        || (np_module(m, "numeric") && n == "_frombuffer")
        || m.starts_with("chumpy")
        || (m.starts_with("scipy.sparse") && matches!(n, "csc_matrix" | "csr_matrix"))
        || (m == "torch._utils" && n.starts_with("_rebuild_"))
}

/// Converts a pickled array-holding object to an array (C order): numpy `ndarray` (numpy 1
/// `numpy.core` and numpy 2 `numpy._core` names, protocol 5 `_frombuffer`), numpy scalars,
/// chumpy `Ch` (its `x`), scipy CSC/CSR matrices (densified, float64) and torch tensors.
pub fn to_ndarray(v: &Value) -> Result<NdArray> {
    let mut dense_left = MAX_DENSE;
    to_ndarray_with(v, &mut storage, &mut dense_left)
}

/// [`to_ndarray`], with torch tensor storages resolved by `storages` — for a torch archive,
/// whose tensors name their storage by a persistent id that only the archive can resolve;
/// `dense_left` is what remains of the file's [`MAX_DENSE`] allowance.
pub(crate) fn to_ndarray_with(
    v: &Value,
    storages: &mut dyn FnMut(&Value) -> Result<ArrayData>,
    dense_left: &mut usize,
) -> Result<NdArray> {
    let o = v.as_object().ok_or_else(|| bad("not an array object"))?;
    let Some((m, n)) = o.callable.global() else {
        return Err(bad("not an array object"));
    };
    match n {
        "_reconstruct" if np_module(m, "multiarray") => reconstruct(o),
        "scalar" if np_module(m, "multiarray") => {
            let a = args(o, 2)?;
            let dt = dtype(&a[0])?;
            let data = match dt.kind {
                'O' => ArrayData::Object(vec![a[1].clone()]),
                _ => decode(dt, &raw_bytes(&a[1])?, 1)?,
            };
            NdArray::new(vec![], data)
        }
        "_frombuffer" if np_module(m, "numeric") => {
            let a = args(o, 4)?;
            let (dt, shape) = (dtype(&a[1])?, dims(&a[2])?);
            let data = decode(dt, &raw_bytes(&a[0])?, count(&shape)?)?;
            match a[3].as_str() {
                Some("F") => NdArray::fortran_to_c(shape, data),
                _ => NdArray::new(shape, data),
            }
        }
        _ if m.starts_with("chumpy") => {
            let x = v
                .get("x")
                .ok_or_else(|| bad(format!("{m}.{n} without 'x'")))?;
            to_ndarray_with(x, storages, dense_left)
        }
        "csc_matrix" | "csr_matrix" if m.starts_with("scipy.sparse") => {
            sparse(v, n == "csc_matrix", dense_left)
        }
        "_rebuild_parameter" if m == "torch._utils" => {
            to_ndarray_with(&args(o, 1)?[0], storages, dense_left)
        }
        "_rebuild_tensor_v2" | "_rebuild_tensor" if m == "torch._utils" => {
            tensor(o, storages, dense_left)
        }
        _ => Err(bad(format!("unsupported object {m}.{n}"))),
    }
}

/// Every array-like entry of a dict with string keys (other entries are skipped).
pub fn arrays_in_dict(v: &Value) -> Result<BTreeMap<String, NdArray>> {
    let Value::Dict(items) = v else {
        return Err(bad("expected a dict at the top level"));
    };
    let (mut out, mut dense_left) = (BTreeMap::new(), MAX_DENSE);
    for (k, v) in items {
        if let (Some(k), true) = (k.as_str(), is_array_like(v)) {
            let a = to_ndarray_with(v, &mut storage, &mut dense_left).map_err(in_key(k))?;
            out.insert(k.to_owned(), a);
        }
    }
    Ok(out)
}

/// The first `n` positional arguments of a call.
pub(crate) fn args(o: &Object, n: usize) -> Result<&[Value]> {
    match o.args.as_seq() {
        Some(a) if a.len() >= n => Ok(a),
        _ => Err(bad(format!("expected {n} arguments"))),
    }
}

pub(crate) fn raw_bytes(v: &Value) -> Result<Cow<'_, [u8]>> {
    v.bytes().ok_or_else(|| bad("array data is not bytes"))
}

pub(crate) fn dims(v: &Value) -> Result<Vec<usize>> {
    let s = v.as_seq().ok_or_else(|| bad("shape is not a tuple"))?;
    s.iter()
        .map(|d| {
            d.as_int()
                .and_then(|d| usize::try_from(d).ok())
                .ok_or_else(|| bad("bad shape"))
        })
        .collect()
}

pub(crate) fn count(shape: &[usize]) -> Result<usize> {
    shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| bad("shape overflows"))
}

/// A pickled `numpy.dtype(code, align, copy)` with state `(version, byteorder, ...)`.
pub(crate) fn dtype(v: &Value) -> Result<Dtype> {
    let o = v
        .as_object()
        .filter(|o| o.callable.global() == Some(("numpy", "dtype")));
    let o = o.ok_or_else(|| bad("expected a numpy.dtype"))?;
    let code = args(o, 1)?[0]
        .as_str()
        .ok_or_else(|| bad("dtype code is not a str"))?;
    let order = o.state.as_ref().and_then(|s| s.as_seq()?.get(1)?.as_str());
    Dtype::parse(&format!("{}{code}", order.unwrap_or("|")))
}

/// `_reconstruct(ndarray, (0,), b'b')` + BUILD `(version, shape, dtype, fortran, data)`.
pub(crate) fn reconstruct(o: &Object) -> Result<NdArray> {
    let st = o
        .state
        .as_ref()
        .and_then(Value::as_seq)
        .ok_or_else(|| bad("ndarray without state"))?;
    let st = match st.len() {
        5 => &st[1..],
        4 => st,
        n => return Err(bad(format!("ndarray state has {n} fields"))),
    };
    let (shape, dt) = (dims(&st[0])?, dtype(&st[1])?);
    let fortran = st[2].as_int().ok_or_else(|| bad("bad fortran flag"))? != 0;
    let n = count(&shape)?;
    let data = if dt.kind == 'O' {
        let items = st[3]
            .as_seq()
            .ok_or_else(|| bad("object array data is not a list"))?;
        if items.len() != n {
            return Err(bad(format!("{} objects for {n} elements", items.len())));
        }
        ArrayData::Object(items.to_vec())
    } else {
        decode(dt, &raw_bytes(&st[3])?, n)?
    };
    if fortran {
        NdArray::fortran_to_c(shape, data)
    } else {
        NdArray::new(shape, data)
    }
}

/// A scipy compressed sparse matrix (state: data, indices, indptr, _shape) as a dense f64.
pub(crate) fn sparse(v: &Value, csc: bool, dense_left: &mut usize) -> Result<NdArray> {
    let field = |k: &str| {
        v.get(k)
            .ok_or_else(|| bad(format!("sparse matrix without '{k}'")))
    };
    let data = to_ndarray(field("data")?)?.to_f64()?;
    let index = |k: &str| -> Result<Vec<usize>> {
        let a = to_ndarray(field(k)?)?.to_i64()?;
        a.into_iter()
            .map(|i| usize::try_from(i).map_err(|_| bad(format!("negative {k}"))))
            .collect()
    };
    let (indices, indptr) = (index("indices")?, index("indptr")?);
    let shape = dims(
        v.get("_shape")
            .or_else(|| v.get("shape"))
            .ok_or_else(|| bad("no _shape"))?,
    )?;
    let [rows, cols] = shape[..] else {
        return Err(bad("sparse shape is not 2-d"));
    };
    let (major, minor) = if csc { (cols, rows) } else { (rows, cols) };
    let ok = indptr.len() == major + 1
        && indptr.windows(2).all(|w| w[0] <= w[1])
        && indptr
            .last()
            .is_some_and(|&e| e <= data.len() && e <= indices.len());
    if !ok {
        return Err(bad("inconsistent sparse indptr"));
    }
    let n = count(&shape).map_err(|_| bad("sparse matrix too large to densify"))?;
    expand(dense_left, n, &format!("sparse matrix {rows}x{cols}"))?;
    let mut dense = vec![0.0; n];
    for j in 0..major {
        for k in indptr[j]..indptr[j + 1] {
            let i = indices[k];
            if i >= minor {
                return Err(bad(format!("sparse index {i} out of range {minor}")));
            }
            let at = if csc { i * cols + j } else { j * cols + i };
            dense[at] += data[k];
        }
    }
    NdArray::new(shape, ArrayData::F64(dense))
}

/// `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`.
pub(crate) fn tensor(
    o: &Object,
    storages: &mut dyn FnMut(&Value) -> Result<ArrayData>,
    dense_left: &mut usize,
) -> Result<NdArray> {
    let a = args(o, 4)?;
    let storage = storages(&a[0])?;
    let offset = a[1]
        .as_int()
        .and_then(|i| usize::try_from(i).ok())
        .ok_or_else(|| bad("offset"))?;
    let (shape, stride) = (dims(&a[2])?, dims(&a[3])?);
    if shape.len() != stride.len() {
        return Err(bad("tensor size and stride differ in length"));
    }
    let n = count(&shape)?;
    if n > 0 {
        let last = shape.iter().zip(&stride).try_fold(offset, |acc, (&d, &s)| {
            (d - 1).checked_mul(s).and_then(|x| acc.checked_add(x))
        });
        if last.is_none_or(|l| l >= storage.len()) {
            return Err(bad("tensor view exceeds its storage"));
        }
    }
    if n > storage.len() {
        expand(dense_left, n, &format!("broadcast tensor {shape:?}"))?;
    }
    let idx = strided_indices(&shape, &stride, offset);
    NdArray::new(shape, storage.gather(&idx))
}

/// A storage pickled by plain pickle: `torch.storage._load_from_bytes(torch.save(storage))`.
pub(crate) fn storage(v: &Value) -> Result<ArrayData> {
    let o = v
        .as_object()
        .filter(|o| o.callable.global() == Some(("torch.storage", "_load_from_bytes")));
    let o = o.ok_or_else(|| bad("tensor storage outside a torch archive"))?;
    let b = raw_bytes(&args(o, 1)?[0])?;
    if b.starts_with(b"PK") {
        zip_storage(&b)
    } else {
        legacy_storage(&b)
    }
}

/// Element type of a storage class such as `torch.FloatStorage`.
pub(crate) fn storage_dtype(v: &Value) -> Result<Dtype> {
    let name = match v.global() {
        Some(("torch", n)) => n,
        _ => return Err(bad("bad storage type")),
    };
    let code = match name {
        "FloatStorage" => "<f4",
        "DoubleStorage" => "<f8",
        "LongStorage" => "<i8",
        "IntStorage" => "<i4",
        "ShortStorage" => "<i2",
        "CharStorage" => "|i1",
        "ByteStorage" | "UntypedStorage" => "|u1",
        "BoolStorage" => "|b1",
        _ => return Err(bad(format!("unsupported storage torch.{name}"))),
    };
    Dtype::parse(code)
}

/// `('storage', type, key, location, numel, ...)` of a persistent id.
pub(crate) fn storage_id(v: &Value) -> Result<(Dtype, String, usize)> {
    let Value::PersistentId(t) = v else {
        return Err(bad("expected a storage persistent id"));
    };
    match t.as_seq() {
        Some([tag, ty, key, _loc, n, ..]) if tag.as_str() == Some("storage") => {
            let key = key.as_str().ok_or_else(|| bad("storage key"))?.to_owned();
            let n = n
                .as_int()
                .and_then(|n| usize::try_from(n).ok())
                .ok_or_else(|| bad("numel"))?;
            Ok((storage_dtype(ty)?, key, n))
        }
        _ => Err(bad("bad storage persistent id")),
    }
}

/// The pre-1.6 `torch.save` format: magic, protocol, sys info, object, keys, raw storages.
pub(crate) fn legacy_storage(b: &[u8]) -> Result<ArrayData> {
    pub(crate) const MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
    let mut pos = 0;
    let mut next = || -> Result<Value> {
        let (v, n) = loads_prefix(&b[pos..])?;
        pos += n;
        Ok(v)
    };
    if next()? != Value::BigInt(MAGIC.to_vec()) {
        return Err(bad("not a torch.save stream"));
    }
    let _protocol = next()?;
    if next()?.get("little_endian") != Some(&Value::Bool(true)) {
        return Err(bad("big-endian torch storage"));
    }
    let (dt, key, _) = storage_id(&next()?)?;
    let keys = next()?;
    let keys = keys.as_seq().ok_or_else(|| bad("storage key list"))?;
    let mut r = Reader { b, pos };
    for k in keys {
        let n = r.len8()?;
        let raw = r.take(n.checked_mul(dt.size).ok_or_else(|| bad("storage size"))?)?;
        if k.as_str() == Some(key.as_str()) {
            return decode(dt, raw, n);
        }
    }
    Err(bad(format!("storage {key} not in the stream")))
}

/// The zip `torch.save` format: `<name>/data.pkl` whose root is a storage persistent id,
/// with the raw little-endian elements in `<name>/data/<key>`.
pub(crate) fn zip_storage(b: &[u8]) -> Result<ArrayData> {
    let zerr = |e: zip::result::ZipError| bad(format!("torch archive: {e}"));
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(b)).map_err(zerr)?;
    let pkl = z
        .file_names()
        .flatten()
        .find(|n| n.ends_with("data.pkl"))
        .map(|n| n.into_owned());
    let pkl = pkl.ok_or_else(|| bad("torch archive without data.pkl"))?;
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    let mut read = |name: &str| -> Result<Vec<u8>> {
        let mut f = z.by_name(name).map_err(zerr)?;
        let mut out = Vec::new();
        f.read_to_end(&mut out)
            .map_err(|e| bad(format!("torch archive: {e}")))?;
        Ok(out)
    };
    let (dt, key, n) = storage_id(&loads(&read(&pkl)?)?)?;
    let raw = read(&format!("{prefix}data/{key}"))?;
    let need = n
        .checked_mul(dt.size)
        .filter(|&s| s <= raw.len())
        .ok_or_else(|| bad("short storage"))?;
    decode(dt, &raw[..need], n)
}
