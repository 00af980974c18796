//! prop3d-frames
