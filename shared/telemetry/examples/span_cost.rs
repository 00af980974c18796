//! What a span and a trace record cost, with tracing off (the default) and on (`prop3d run --trace`).
//!
//! `cargo run -p prop3d-telemetry --example span_cost [--release]`; prints ns per call. With a trace
//! directory argument the recorder is on (as in a traced stage): `... --example span_cost -- /tmp/t`.
//! The numbers go to docs/benchmarks.md; nothing is asserted.

use std::time::Instant;

fn per_call(n: u64, f: impl Fn(u64)) -> f64 {
    let t = Instant::now();
    for i in 0..n {
        f(i);
    }
    t.elapsed().as_nanos() as f64 / n as f64
}

fn main() {
    if let Some(dir) = std::env::args().nth(1) {
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var(prop3d_telemetry::trace::TRACE_DIR_ENV, &dir) };
    }
    prop3d_telemetry::init("span-cost");
    let on = prop3d_telemetry::trace::enabled();
    let n = 2_000_000;
    let span = per_call(n, |i| {
        let _s = tracing::trace_span!("phase").entered();
        std::hint::black_box(i);
    });
    let nested = per_call(n, |i| {
        let _a = tracing::trace_span!("outer").entered();
        let _b = tracing::trace_span!("inner").entered();
        std::hint::black_box(i);
    });
    let frame = per_call(n, |i| {
        prop3d_telemetry::trace::frame(2, "depth/frame", i, i, i, i + 1);
    });
    let empty = per_call(n, |i| {
        std::hint::black_box(i);
    });
    println!(
        "tracing {}: loop {empty:.1} ns, span {span:.1} ns, two nested spans {nested:.1} ns, \
         frame record {frame:.1} ns (per call, {n} calls)",
        if on { "on" } else { "off" }
    );
    if on && let Ok(Some(p)) = prop3d_telemetry::trace::flush() {
        println!("events in {}", p.display());
    }
}
