//! prop3d-bus
