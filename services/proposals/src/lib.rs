//! prop3d-proposals
