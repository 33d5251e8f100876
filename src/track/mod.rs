//! Faces through a video: each frame read by the pipeline, cropped where the previous frame's
//! face was when there are no landmarks, and its parameters smoothed over time
//! ([`filter`]: the one-euro filter per scalar and on SO(3)).

pub mod filter;

pub use filter::{OneEuro, OneEuroParams, ParamSmoother, So3OneEuro};
