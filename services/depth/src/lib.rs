//! prop3d-depth
