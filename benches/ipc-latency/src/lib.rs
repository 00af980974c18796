//! prop3d-ipc-latency
