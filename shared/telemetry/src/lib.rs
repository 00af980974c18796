//! prop3d-telemetry
