//! What happens to the photo around the networks: the face crop and its inverse ([`crop`]),
//! the masks that choose what the translator sees ([`mask`]) and the test-time views that
//! re-read a face in shifted and zoomed crops ([`views`]), and an edit composed back into
//! the photo ([`compose`]); and faces turned to large poses for synthetic data ([`profile`]).

pub mod compose;
pub mod crop;
pub mod mask;
pub mod profile;
pub mod views;
