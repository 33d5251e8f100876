//! Typed, length-checked reads of a bundle's tensors.

use super::*;

/// Typed, length-checked reads of named tensors.
pub(crate) struct Reader<'a, 'b> {
    pub(crate) st: &'a SafeTensors<'b>,
}

impl Reader<'_, '_> {
    pub(crate) fn get(&self, name: &str) -> Result<TensorView<'_>> {
        self.st
            .tensor(name)
            .map_err(|_| SmirkError::missing("bundle", vec![name.to_string()]))
    }

    pub(crate) fn check_len(name: &str, got: usize, want: Option<usize>) -> Result<()> {
        match want {
            Some(w) if w != got => Err(SmirkError::shape(
                format!("bundle {name}"),
                format!("{w} values"),
                got.to_string(),
            )),
            _ => Ok(()),
        }
    }

    pub(crate) fn f32s(&self, name: &str, len: usize) -> Result<Vec<f32>> {
        let t = self.get(name)?;
        let d = t.data();
        let out: Vec<f32> = match t.dtype() {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F16 => d
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            other => {
                return Err(SmirkError::format(
                    format!("bundle {name}"),
                    format!("dtype {other:?}, expected F32 or F16"),
                ));
            }
        };
        Self::check_len(name, out.len(), Some(len))?;
        Ok(out)
    }

    pub(crate) fn u32s(&self, name: &str, len: Option<usize>) -> Result<Vec<u32>> {
        let t = self.get(name)?;
        if t.dtype() != Dtype::U32 {
            return Err(SmirkError::format(
                format!("bundle {name}"),
                format!("dtype {:?}, expected U32", t.dtype()),
            ));
        }
        let out: Vec<u32> = t
            .data()
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Self::check_len(name, out.len(), len)?;
        Ok(out)
    }

    pub(crate) fn i64s(&self, name: &str, len: usize) -> Result<Vec<i64>> {
        let t = self.get(name)?;
        if t.dtype() != Dtype::I64 {
            return Err(SmirkError::format(
                format!("bundle {name}"),
                format!("dtype {:?}, expected I64", t.dtype()),
            ));
        }
        let out: Vec<i64> = t
            .data()
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        Self::check_len(name, out.len(), Some(len))?;
        Ok(out)
    }
}
