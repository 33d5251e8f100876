//! Kernels on channel-major (CHW) maps: the translator's convolutions and pooling.

mod conv1x1;
mod conv_transpose;
mod max_pool;
mod winograd;

pub use conv_transpose::ConvTranspose2x2;
pub use conv1x1::Conv1x1;
pub use max_pool::max_pool2;
pub use winograd::Winograd3x3;
