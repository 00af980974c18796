#![no_main]
//! `validate()` of the wire message behind `frames_stereo` (see fuzz/harness/frames.rs).

#[path = "../harness/frames.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| harness::stereo(data));
