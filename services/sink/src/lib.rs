//! prop3d-sink
