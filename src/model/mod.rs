//! The networks and the face model: the FLAME layer ([`flame`]), SMIRK's encoder
//! ([`encoder`]) and translator ([`translator`]), BatchNorm folding for inference ([`fold`]),
//! the checkpoints they load from ([`weights`]) and the bundle that carries them all
//! ([`bundle`]).

pub mod bundle;
pub mod encoder;
pub mod fit;
pub mod flame;
pub mod fold;
pub mod translator;
pub mod weights;
