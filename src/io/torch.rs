//! PyTorch checkpoints (`torch.save`, zip format of PyTorch ≥ 1.6) read from bytes, so that a
//! user's `SMIRK_em1.pt` converts in the browser too.
//!
//! Why our own: burn-store's `PytorchReader` reads tensor data through a file handle (its
//! `from_reader` takes a plain pickle only, "tensor data lives outside the pickle"), and wasm
//! has no files. The archive is `<name>/data.pkl`, a pickle whose tensors name their storage
//! by a persistent id `('storage', torch.FloatStorage, key, location, numel)`, and
//! `<name>/data/<key>` holding each storage's raw little-endian elements. The pickle goes
//! through this crate's safe pickle reader; storages are read from the zip on demand.

use std::collections::BTreeMap;
use std::io::{Cursor, Read};

use super::NdArray;
use super::pickle::{MAX_DENSE, Value, is_array_like, loads, storage_id, to_ndarray_with};
use crate::error::{Result, SmirkError};

fn bad(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("checkpoint", msg)
}

/// Every tensor of a zip `torch.save` checkpoint whose root is a dict (a state dict, as
/// `SMIRK_em1.pt` is), by key, as C-order arrays; entries that are not tensors are skipped.
pub fn read_checkpoint(bytes: &[u8]) -> Result<BTreeMap<String, NdArray>> {
    if !super::is_zip(bytes) {
        return Err(bad(
            "not a zip torch checkpoint (torch.save of PyTorch ≥ 1.6 expected)",
        ));
    }
    let zerr = |e: zip::result::ZipError| bad(format!("torch archive: {e}"));
    let mut z = zip::ZipArchive::new(Cursor::new(bytes)).map_err(zerr)?;
    let pkl = z
        .file_names()
        .flatten()
        .find(|n| n.ends_with("/data.pkl") || *n == "data.pkl")
        .map(|n| n.into_owned())
        .ok_or_else(|| bad("torch archive without data.pkl"))?;
    let prefix = pkl[..pkl.len() - "data.pkl".len()].to_owned();
    let mut read = |name: &str, limit: usize| -> Result<Vec<u8>> {
        let f = z.by_name(name).map_err(zerr)?;
        // The size in the zip's directory is a claim: reserve no more than the archive holds.
        let claimed = usize::try_from(f.size()).unwrap_or(usize::MAX);
        let mut out = Vec::with_capacity(claimed.min(limit).min(bytes.len()));
        f.take(limit as u64)
            .read_to_end(&mut out)
            .map_err(|e| bad(format!("{name}: {e}")))?;
        Ok(out)
    };
    if let Ok(order) = read(&format!("{prefix}byteorder"), 16)
        && order.trim_ascii() != b"little"
    {
        return Err(bad(format!(
            "byte order {:?}: only little-endian checkpoints are read",
            String::from_utf8_lossy(&order)
        )));
    }
    let root = loads(&read(&pkl, usize::MAX)?)?;
    let Value::Dict(items) = &root else {
        return Err(bad(
            "the checkpoint's root is not a dict (a state dict expected)",
        ));
    };
    let mut storages = |id: &Value| -> Result<super::ArrayData> {
        let (dt, key, n) = storage_id(id)?;
        let need = n
            .checked_mul(dt.size)
            .ok_or_else(|| bad("storage size overflows"))?;
        let raw = read(&format!("{prefix}data/{key}"), need)?;
        if raw.len() != need {
            return Err(bad(format!(
                "storage {key}: {} bytes, {need} expected (truncated?)",
                raw.len()
            )));
        }
        super::dtype::decode(dt, &raw, n)
    };
    let (mut out, mut dense_left) = (BTreeMap::new(), MAX_DENSE);
    for (k, v) in items {
        if let (Some(k), true) = (k.as_str(), is_array_like(v)) {
            let a = to_ndarray_with(v, &mut storages, &mut dense_left).map_err(super::in_key(k))?;
            out.insert(k.to_owned(), a);
        }
    }
    if out.is_empty() {
        return Err(bad("no tensors in the checkpoint"));
    }
    Ok(out)
}
