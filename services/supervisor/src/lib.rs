//! prop3d-supervisor
