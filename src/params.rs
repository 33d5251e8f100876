//! FLAME parameters of one face as plain numbers (what `params.json` holds and what edits
//! change), with conversion to the tensor batch the FLAME layer takes.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{Result, SmirkError};

/// One face's parameters: what the encoder reads and the FLAME layer takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaceParams {
    pub shape: Vec<f32>,
    pub expression: Vec<f32>,
    /// Global rotation, axis-angle (3).
    pub pose: Vec<f32>,
    /// [opening, side, side] (3).
    pub jaw: Vec<f32>,
    /// [left, right] closure in [0, 1] (2).
    pub eyelid: Vec<f32>,
    /// Orthographic camera (s, tx, ty).
    pub cam: Vec<f32>,
}

/// `expression.3` → (`expression`, Some(3)); `jaw` → (`jaw`, None).
fn parse_key(key: &str) -> Result<(&str, Option<usize>)> {
    match key.split_once('.') {
        Some((n, i)) => {
            let i = i
                .parse()
                .map_err(|_| SmirkError::Invalid(format!("{i:?} is not an index")))?;
            Ok((n, Some(i)))
        }
        None => Ok((key, None)),
    }
}

impl FaceParams {
    /// The mean of several reads of the same face, value by value (`None` for none).
    pub fn mean(reads: &[FaceParams]) -> Option<FaceParams> {
        let first = reads.first()?;
        let n = reads.len() as f32;
        let m = |f: fn(&FaceParams) -> &Vec<f32>| -> Vec<f32> {
            (0..f(first).len())
                .map(|j| reads.iter().map(|r| f(r)[j]).sum::<f32>() / n)
                .collect()
        };
        Some(FaceParams {
            shape: m(|r| &r.shape),
            expression: m(|r| &r.expression),
            pose: m(|r| &r.pose),
            jaw: m(|r| &r.jaw),
            eyelid: m(|r| &r.eyelid),
            cam: m(|r| &r.cam),
        })
    }

    /// The field called `name`.
    fn field_mut(&mut self, name: &str) -> Result<&mut Vec<f32>> {
        Ok(match name {
            "shape" => &mut self.shape,
            "expression" => &mut self.expression,
            "pose" => &mut self.pose,
            "jaw" => &mut self.jaw,
            "eyelid" => &mut self.eyelid,
            "cam" => &mut self.cam,
            other => {
                return Err(SmirkError::Invalid(format!(
                    "unknown parameter {other:?}: use shape, expression, pose, jaw, eyelid or cam"
                )));
            }
        })
    }

    /// Set `name.i` to `value`; without an index, every element of `name` — except `jaw`,
    /// where the bare name means the opening (`jaw.0`).
    pub fn set(&mut self, name: &str, index: Option<usize>, value: f32) -> Result<()> {
        if !value.is_finite() {
            return Err(SmirkError::Invalid(format!(
                "{name}: value {value} is not finite"
            )));
        }
        let index = if name == "jaw" {
            Some(index.unwrap_or(0))
        } else {
            index
        };
        let field = self.field_mut(name)?;
        match index {
            Some(i) if i < field.len() => field[i] = value,
            Some(i) => {
                return Err(SmirkError::Invalid(format!(
                    "{name}.{i}: {name} has {} values",
                    field.len()
                )));
            }
            None => field.iter_mut().for_each(|v| *v = value),
        }
        Ok(())
    }

    /// Apply edits written as `jaw=0.3,expression.3=1.5,eyelid.0=1`.
    pub fn apply_edits(&mut self, spec: &str) -> Result<()> {
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (key, value) = item.split_once('=').ok_or_else(|| {
                SmirkError::Invalid(format!(
                    "edit {item:?}: expected name=value or name.index=value"
                ))
            })?;
            let value: f32 = value.trim().parse().map_err(|_| {
                SmirkError::Invalid(format!("edit {item:?}: {value:?} is not a number"))
            })?;
            let (name, index) = parse_key(key.trim())
                .map_err(|e| SmirkError::Invalid(format!("edit {item:?}: {e}")))?;
            self.set(name, index, value)?;
        }
        Ok(())
    }

    /// Replace every value of the field `name`; `values` must have its length.
    pub fn set_values(&mut self, name: &str, values: &[f32]) -> Result<()> {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid(format!(
                "{name}.{i}: value {} is not finite",
                values[i]
            )));
        }
        let field = self.field_mut(name)?;
        if field.len() != values.len() {
            return Err(SmirkError::shape(
                name,
                format!("{} values", field.len()),
                values.len().to_string(),
            ));
        }
        field.copy_from_slice(values);
        Ok(())
    }

    /// Apply changes given as a JSON object, what the JavaScript API passes:
    /// `{"jaw": 0.3, "expression.3": 1.5, "eyelid": [1, 0]}`. A number follows [`Self::set`]'s
    /// rules (`name` or `name.index`), an array replaces the whole field
    /// ([`Self::set_values`]); anything else (`null` for a NaN, a string) is an error naming
    /// the key. Nothing is changed unless every change applies.
    pub fn apply_changes_json(&mut self, json: &str) -> Result<()> {
        let changes: serde_json::Map<String, serde_json::Value> = serde_json::from_str(json)
            .map_err(|e| SmirkError::Invalid(format!("changes: not a JSON object ({e})")))?;
        let number = |key: &str, v: &serde_json::Value| {
            v.as_f64()
                .map(|x| x as f32)
                .ok_or_else(|| SmirkError::Invalid(format!("changes {key:?}: {v} is not a number")))
        };
        let mut out = self.clone();
        for (key, v) in &changes {
            let (name, index) =
                parse_key(key).map_err(|e| SmirkError::Invalid(format!("changes {key:?}: {e}")))?;
            match (v, index) {
                (serde_json::Value::Array(items), None) => {
                    let values = items
                        .iter()
                        .enumerate()
                        .map(|(i, x)| number(&format!("{key}.{i}"), x))
                        .collect::<Result<Vec<f32>>>()?;
                    out.set_values(name, &values)?;
                }
                (v, index) => out.set(name, index, number(key, v)?)?,
            }
        }
        *self = out;
        Ok(())
    }

    /// Check lengths and finiteness.
    pub fn validate(&self) -> Result<()> {
        for (name, v, len) in [
            ("pose", &self.pose, 3),
            ("jaw", &self.jaw, 3),
            ("eyelid", &self.eyelid, 2),
            ("cam", &self.cam, 3),
        ] {
            if v.len() != len {
                return Err(SmirkError::shape(
                    name,
                    format!("{len} values"),
                    v.len().to_string(),
                ));
            }
        }
        for (name, v) in [
            ("shape", &self.shape),
            ("expression", &self.expression),
            ("pose", &self.pose),
            ("jaw", &self.jaw),
            ("eyelid", &self.eyelid),
            ("cam", &self.cam),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(SmirkError::Invalid(format!("{name}.{i} is {}", v[i])));
            }
        }
        Ok(())
    }

    /// A batch of one for the FLAME layer.
    pub fn to_flame(&self, device: &Device) -> Result<FlameParams> {
        self.validate()?;
        let t =
            |v: &[f32]| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [1, v.len()]), device);
        Ok(FlameParams {
            shape: t(&self.shape),
            expression: t(&self.expression),
            pose: t(&self.pose),
            jaw: t(&self.jaw),
            eyelid: t(&self.eyelid),
            neck: None,
            eyes: None,
        })
    }

    pub fn cam3(&self) -> [f32; 3] {
        [self.cam[0], self.cam[1], self.cam[2]]
    }
}

/// A batch of FLAME parameters, each `[N, k]`. Shorter shape/expression are zero-padded.
#[derive(Debug, Clone)]
pub struct FlameParams {
    pub shape: Tensor<2>,
    pub expression: Tensor<2>,
    /// Global rotation, axis-angle.
    pub pose: Tensor<2>,
    pub jaw: Tensor<2>,
    /// [left, right] closure.
    pub eyelid: Tensor<2>,
    /// Zero when absent.
    pub neck: Option<Tensor<2>>,
    /// Both eyes, 6 values; zero when absent.
    pub eyes: Option<Tensor<2>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> FaceParams {
        FaceParams {
            shape: vec![0.0; 4],
            expression: vec![0.0; 3],
            pose: vec![0.0; 3],
            jaw: vec![0.0; 3],
            eyelid: vec![0.0; 2],
            cam: vec![8.0, 0.0, 0.0],
        }
    }

    #[test]
    fn edits_follow_the_documented_rules() {
        let mut q = p();
        q.apply_edits("jaw=0.3, expression.2=1.5,eyelid=1").unwrap();
        assert_eq!(q.jaw, vec![0.3, 0.0, 0.0]);
        assert_eq!(q.expression, vec![0.0, 0.0, 1.5]);
        assert_eq!(q.eyelid, vec![1.0, 1.0]);
    }

    #[test]
    fn json_changes_follow_the_same_rules() {
        let mut q = p();
        q.apply_changes_json(r#"{"jaw": 0.3, "expression.2": 1.5, "eyelid": [1, 0.5]}"#)
            .unwrap();
        assert_eq!(q.jaw, vec![0.3, 0.0, 0.0]);
        assert_eq!(q.expression, vec![0.0, 0.0, 1.5]);
        assert_eq!(q.eyelid, vec![1.0, 0.5]);
        q.apply_changes_json(r#"{"expression": 2}"#).unwrap();
        assert_eq!(q.expression, vec![2.0; 3]);
    }

    /// A number from JavaScript is read as the f64 JavaScript meant, then rounded to f32 as
    /// `Math.fround` does: serde_json's fast parse was one f64 step off for some decimals, which
    /// then rounded to the neighbouring f32.
    #[test]
    fn json_numbers_round_as_javascript_does() {
        let mut q = p();
        q.apply_changes_json(r#"{"expression.1": -0.24482173472642899}"#)
            .unwrap();
        assert_eq!(q.expression[1], -0.244_821_734_726_428_99_f64 as f32);
    }

    #[test]
    fn bad_json_changes_are_errors_and_change_nothing() {
        for (bad, needle) in [
            (r#"{"nose": 1}"#, "unknown parameter"),
            (r#"{"jaw": 0.5, "expression.9": 1}"#, "expression.9"),
            (r#"{"eyelid": [1, 2, 3]}"#, "eyelid"),
            (r#"{"jaw": null}"#, "not a number"),
            (r#"{"cam": [1, null, 0]}"#, "cam.1"),
            (r#"{"jaw": "x"}"#, "not a number"),
            (r#"{"expression.a": 1}"#, "not an index"),
            ("[1]", "not a JSON object"),
        ] {
            let mut q = p();
            let e = q.apply_changes_json(bad).unwrap_err().to_string();
            assert!(e.contains(needle), "{bad}: {e}");
            assert_eq!(q, p(), "{bad} changed the parameters");
        }
    }

    #[test]
    fn bad_edits_are_errors() {
        for bad in [
            "jaw",
            "nose=1",
            "expression.9=1",
            "jaw=x",
            "expression.a=1",
            "jaw=NaN",
        ] {
            assert!(p().apply_edits(bad).is_err(), "{bad}");
        }
    }
}
