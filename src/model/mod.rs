//! The networks and the face model: the FLAME layer ([`flame`]), SMIRK's encoder
//! ([`encoder`]) and translator ([`translator`]), BatchNorm folding for inference ([`fold`]),
//! the checkpoints they load from ([`weights`]) and the bundle that carries them all
//! ([`bundle`]), and the map from a face's parameters to ARKit's blendshapes ([`arkit`]).

pub mod arkit;
pub mod bundle;
pub mod encoder;
pub mod fit;
pub mod flame;
pub mod fold;
pub mod translator;
pub mod weights;
