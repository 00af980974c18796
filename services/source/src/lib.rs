//! prop3d-source
