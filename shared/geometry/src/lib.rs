//! prop3d-geometry
