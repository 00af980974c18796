//! prop3d-ground
