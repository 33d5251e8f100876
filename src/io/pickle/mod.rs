//! A safe pickle reader (protocols 0–5) that rebuilds any object graph into a [`Value`] tree
//! without running code, plus converters from the objects that hold arrays to [`NdArray`]:
//! numpy arrays and scalars, chumpy `Ch`, scipy `csc_matrix`/`csr_matrix`, and torch tensors
//! pickled with plain pickle (`torch.storage._load_from_bytes`).
//!
//! Why our own: the maintained crates do not fit. `serde-pickle` maps only built-in types
//! and replaces an object by its `BUILD` state, so `numpy.dtype('f8')` loses its type code and
//! unknown globals (`numpy.core.multiarray._reconstruct`, `chumpy.ch.Ch`, scipy) are errors
//! or `None`; `pytorch-reader` (burn) keeps every non-torch object opaque
//! (`Object::Opaque(name)`, its state dropped). FLAME's `generic_model.pkl` needs all three.
//!
//! Hardening: no globals are ever imported or called; truncated input, unknown opcodes, stack
//! underflow, cycles and over-deep nesting are [`SmirkError::Format`], never a panic; what
//! the opcodes build (container slots, copied bytes) and shared sub-objects copied out are
//! held to budgets proportional to the input (no exponential or quadratic blow-up).

mod materialize;
mod numpy;
mod text;
mod vm;

pub(crate) use numpy::{MAX_DENSE, storage_id, to_ndarray_with};
pub use numpy::{arrays_in_dict, is_array_like, to_ndarray};
use {materialize::*, text::*, vm::*};

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::Read;

use super::dtype::{Dtype, decode};
use super::{ArrayData, NdArray, in_key, strided_indices};
use crate::error::{Result, SmirkError};

/// A Python object as rebuilt from a pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer beyond `i64`: little-endian two's complement, as LONG1/LONG4 store it.
    BigInt(Vec<u8>),
    Float(f64),
    /// `str`; Python 2 byte strings are decoded as latin1 (see [`Value::bytes`]).
    Str(String),
    /// `bytes` and `bytearray`.
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// `set` and `frozenset`, in pickle order.
    Set(Vec<Value>),
    /// `dict`, in insertion order (keys need not be strings).
    Dict(Vec<(Value, Value)>),
    /// A reference to a module-level name (class or function), never resolved.
    Global {
        module: String,
        name: String,
    },
    /// The result of calling something (REDUCE, NEWOBJ, INST, OBJ), with what BUILD gave it.
    Object(Box<Object>),
    /// A persistent id (torch archives use these for storages).
    PersistentId(Box<Value>),
}

/// An object a pickle constructs: `callable(*args, **kwargs)`, then `__setstate__(state)`,
/// plus items appended (`list` subclasses) or set (`dict` subclasses) afterwards.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub callable: Value,
    pub args: Value,
    pub kwargs: Option<Value>,
    pub state: Option<Value>,
    pub list_items: Vec<Value>,
    pub dict_items: Vec<(Value, Value)>,
}

impl Value {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// An integer (bools count as 0/1, as in Python).
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// The items of a tuple or list.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// `(module, name)` of a global.
    pub fn global(&self) -> Option<(&str, &str)> {
        match self {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    pub fn as_object(&self) -> Option<&Object> {
        match self {
            Value::Object(o) => Some(o),
            _ => None,
        }
    }

    /// `module.name` of the class or function that built this object.
    pub fn type_name(&self) -> Option<String> {
        let (m, n) = self.as_object()?.callable.global()?;
        Some(format!("{m}.{n}"))
    }

    /// Raw bytes of `bytes`, or of a Python 2 string decoded as latin1 (lossless: chars
    /// 0–255 are the original bytes). `None` for other values.
    pub fn bytes(&self) -> Option<Cow<'_, [u8]>> {
        match self {
            Value::Bytes(b) => Some(Cow::Borrowed(b)),
            Value::Str(s) if s.is_ascii() => Some(Cow::Borrowed(s.as_bytes())),
            Value::Str(s) => s.chars().map(|c| u8::try_from(c as u32).ok()).collect(),
            _ => None,
        }
    }

    /// The entry under a string key of a dict, or of an object's state dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        fn find<'v>(items: &'v [(Value, Value)], key: &str) -> Option<&'v Value> {
            items
                .iter()
                .find(|(k, _)| k.as_str() == Some(key))
                .map(|(_, v)| v)
        }
        match self {
            Value::Dict(items) => find(items, key),
            Value::Object(o) => match &o.state {
                Some(Value::Dict(items)) => find(items, key),
                _ => find(&o.dict_items, key),
            },
            _ => None,
        }
    }
}

fn err(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("pickle", msg)
}

/// Parses a whole pickle (the first one in `bytes`; anything after STOP is ignored).
pub fn loads(bytes: &[u8]) -> Result<Value> {
    loads_prefix(bytes).map(|(v, _)| v)
}

/// Parses one pickle from the start of `bytes`; returns it and the number of bytes it used.
pub(crate) fn loads_prefix(bytes: &[u8]) -> Result<(Value, usize)> {
    let mut vm = Vm {
        r: Reader { b: bytes, pos: 0 },
        budget: budget(bytes.len()),
        ..Vm::default()
    };
    let root = vm.run()?;
    let budget = 4 * vm.nodes.len() + 1_000_000;
    // Copies of shared str/bytes: twice the input and 4 MiB (each copy may be decoded into
    // an array, a `|S1` one at 25 bytes an element).
    let byte_budget = 2 * bytes.len() + (4 << 20);
    let mut m = Materializer {
        vm: &mut vm,
        nodes_left: budget,
        bytes_left: byte_budget,
    };
    let value = m.value(root, 0, true)?;
    Ok((value, vm.r.pos))
}
