//! The x86-64 bodies of the channels-last kernels, one per instruction set.

mod pointwise;
mod stem;

pub(crate) use pointwise::*;
pub(crate) use stem::*;
