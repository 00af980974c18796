//! `prop3d-ipc-latency`: one-way latency of one hop between two processes, through the prop3d bus
//! (iceoryx2 shared memory, subscriber blocked in a WaitSet) and through a Unix domain socket that copies
//! the same bytes, in the same run, for 64 B, a 1242x375 RGB image and a 6 MB point cloud.
//!
//! The publisher stamps CLOCK_MONOTONIC (system-wide) right before sending; the receiving process stamps
//! when the whole message is in its hands. On the bus the producer writes its data in place in the loaned
//! sample (as a stage does); on the socket it writes the bytes from its buffer and the receiver reads them
//! into its own. Messages are spaced (`--gap-us`) so that no queue builds up.
//!
//! `cargo run --release -p prop3d-ipc-latency -- [--samples N]`

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::ZeroCopySend;
use prop3d_bus::{Bus, Topic};
use prop3d_frames::{FrameHeader, Message, StageId, WireError, now_ns};
use prop3d_telemetry::LatencyRecorder;

/// A raw byte message for the benchmark.
#[derive(Debug)]
struct Blob;

#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("prop3d.bench.Blob.v1")]
#[repr(C)]
struct BlobHeader {
    frame: FrameHeader,
    len: u64,
}

impl Message for Blob {
    type Header = BlobHeader;
    type Elem = u8;
    const NAME: &'static str = "Blob";
    fn frame(h: &BlobHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut BlobHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &BlobHeader) -> Result<usize, WireError> {
        Ok(h.len as usize)
    }
}

const TOPIC: Topic<Blob> = Topic::new("prop3d/v1/bench/blob");

#[derive(Debug, Parser)]
struct Args {
    /// Messages per payload size and transport.
    #[arg(long, default_value_t = 1000)]
    samples: usize,
    /// Pause between messages (µs).
    #[arg(long, default_value_t = 2000)]
    gap_us: u64,
    /// Internal: run as the receiving process.
    #[arg(long, hide = true)]
    child: Option<String>,
    #[arg(long, hide = true)]
    prefix: Option<String>,
    #[arg(long, hide = true)]
    socket: Option<String>,
}

const SIZES: [(&str, usize); 3] = [
    ("64 B", 64),
    ("1242x375 RGB (1.4 MB)", 1242 * 375 * 3),
    ("6 MB point cloud", 6 * 1024 * 1024),
];

fn topic_prefix(prefix: &str, k: usize) -> String {
    format!("{prefix}size{k}/")
}

fn print_summaries(recs: &[LatencyRecorder]) {
    for r in recs {
        let s = r.summary();
        println!("{} {} {} {}", s.count, s.p50_ms, s.p99_ms, s.max_ms);
    }
}

fn child_bus(prefix: &str, samples: usize) -> anyhow::Result<()> {
    let buses: Vec<Bus> = (0..SIZES.len())
        .map(|k| Bus::with_prefix("bench-rx", &topic_prefix(prefix, k)))
        .collect::<Result<_, _>>()?;
    let subs: Vec<_> = buses
        .iter()
        .map(|b| b.subscriber(TOPIC))
        .collect::<Result<_, _>>()?;
    println!("ready");
    std::io::stdout().flush()?;
    let mut recs: Vec<LatencyRecorder> = (0..SIZES.len())
        .map(|_| LatencyRecorder::new(samples))
        .collect();
    let listeners: Vec<_> = subs.iter().map(|s| s.listener()).collect();
    prop3d_bus::wait_loop(&listeners, Duration::from_secs(5), |_| {
        for (sub, rec) in subs.iter().zip(recs.iter_mut()) {
            while let Ok(Some(r)) = sub.receive() {
                let now = now_ns();
                // Touch the payload as a consumer would (first and last byte).
                let p = r.payload();
                std::hint::black_box((p.first(), p.last()));
                rec.record(now.saturating_sub(r.frame().sensor_ts_ns));
            }
        }
        recs.iter().any(|r| (r.total() as usize) < samples)
    })?;
    print_summaries(&recs);
    Ok(())
}

fn child_socket(path: &str, samples: usize) -> anyhow::Result<()> {
    let listener = UnixListener::bind(path).with_context(|| format!("binding {path}"))?;
    println!("ready");
    std::io::stdout().flush()?;
    let (mut s, _) = listener.accept()?;
    let mut bufs: Vec<Vec<u8>> = SIZES.iter().map(|(_, n)| vec![0u8; *n]).collect();
    let mut head = [0u8; 16];
    let mut recs: Vec<LatencyRecorder> = (0..SIZES.len())
        .map(|_| LatencyRecorder::new(samples))
        .collect();
    for _ in 0..samples * SIZES.len() {
        s.read_exact(&mut head)?;
        let ts = u64::from_le_bytes(head[..8].try_into()?);
        let k = u64::from_le_bytes(head[8..].try_into()?) as usize;
        let buf = bufs.get_mut(k).context("bad size index")?;
        s.read_exact(buf)?;
        let now = now_ns();
        std::hint::black_box((buf.first(), buf.last()));
        recs[k].record(now.saturating_sub(ts));
    }
    print_summaries(&recs);
    Ok(())
}

fn parse_child_summaries(out: &str) -> anyhow::Result<Vec<LatencyRecorderSummary>> {
    let lines: Vec<&str> = out.lines().collect();
    anyhow::ensure!(
        lines.len() >= SIZES.len(),
        "the receiving process printed too little: {out:?}"
    );
    lines[lines.len() - SIZES.len()..]
        .iter()
        .map(|line| {
            let v: Vec<f64> = line
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .with_context(|| format!("bad summary line {line:?}"))?;
            anyhow::ensure!(v.len() == 4, "bad summary line {line:?}");
            Ok(LatencyRecorderSummary {
                count: v[0] as usize,
                p50_us: v[1] * 1000.0,
                p99_us: v[2] * 1000.0,
                max_us: v[3] * 1000.0,
            })
        })
        .collect()
}

#[derive(Debug)]
struct LatencyRecorderSummary {
    count: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn spawn_child(args: &[String]) -> anyhow::Result<std::process::Child> {
    let mut child = Command::new(std::env::current_exe()?)
        .args(args)
        .stdout(Stdio::piped())
        .spawn()?;
    // Wait for "ready".
    let out = child.stdout.as_mut().context("child stdout")?;
    let mut b = [0u8; 6];
    out.read_exact(&mut b)?;
    anyhow::ensure!(&b == b"ready\n", "the receiving process did not start");
    Ok(child)
}

fn finish(child: std::process::Child) -> anyhow::Result<Vec<LatencyRecorderSummary>> {
    let out = child.wait_with_output()?;
    anyhow::ensure!(out.status.success(), "receiver failed: {:?}", out.status);
    parse_child_summaries(&String::from_utf8_lossy(&out.stdout))
}

/// Sizes interleaved message by message, so machine noise hits every size alike.
fn bench_bus(a: &Args) -> anyhow::Result<Vec<LatencyRecorderSummary>> {
    let prefix = format!("bench-{}/", std::process::id());
    let child = spawn_child(&[
        "--child".into(),
        "bus".into(),
        "--prefix".into(),
        prefix.clone(),
        "--samples".into(),
        a.samples.to_string(),
    ])?;
    let buses: Vec<Bus> = (0..SIZES.len())
        .map(|k| Bus::with_prefix("bench-tx", &topic_prefix(&prefix, k)))
        .collect::<Result<_, _>>()?;
    let mut pubs: Vec<_> = buses
        .iter()
        .zip(SIZES)
        .map(|(b, (_, n))| b.publisher(TOPIC, StageId::Source, n))
        .collect::<Result<_, _>>()?;
    std::thread::sleep(Duration::from_millis(100));
    for i in 0..a.samples {
        for (p, (_, size)) in pubs.iter_mut().zip(SIZES) {
            let header = BlobHeader {
                frame: FrameHeader::new(i as u64 + 1, 0),
                len: size as u64,
            };
            p.publish(size, header, now_ns(), |h, dst| {
                // The producer writes its data in place, then stamps.
                for d in dst.iter_mut() {
                    d.write(0);
                }
                h.frame.sensor_ts_ns = now_ns();
                Ok::<(), std::convert::Infallible>(())
            })
            .map_err(|e| anyhow::anyhow!("{e}"))?;
            std::thread::sleep(Duration::from_micros(a.gap_us));
        }
    }
    finish(child)
}

fn bench_socket(a: &Args) -> anyhow::Result<Vec<LatencyRecorderSummary>> {
    let path = std::env::temp_dir().join(format!("prop3d-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let child = spawn_child(&[
        "--child".into(),
        "socket".into(),
        "--socket".into(),
        path.to_string_lossy().into_owned(),
        "--samples".into(),
        a.samples.to_string(),
    ])?;
    let mut s = UnixStream::connect(&path)?;
    let bufs: Vec<Vec<u8>> = SIZES.iter().map(|(_, n)| vec![0u8; *n]).collect();
    for _ in 0..a.samples {
        for (k, buf) in bufs.iter().enumerate() {
            let mut head = [0u8; 16];
            head[..8].copy_from_slice(&now_ns().to_le_bytes());
            head[8..].copy_from_slice(&(k as u64).to_le_bytes());
            s.write_all(&head)?;
            s.write_all(buf)?;
            std::thread::sleep(Duration::from_micros(a.gap_us));
        }
    }
    let r = finish(child);
    let _ = std::fs::remove_file(&path);
    r
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    match a.child.as_deref() {
        Some("bus") => return child_bus(a.prefix.as_deref().unwrap_or(""), a.samples),
        Some("socket") => return child_socket(a.socket.as_deref().context("--socket")?, a.samples),
        Some(other) => anyhow::bail!("unknown child mode {other}"),
        None => {}
    }
    println!(
        "one-way latency, {} messages per row, {} µs apart (µs)\n",
        a.samples, a.gap_us
    );
    println!(
        "| {:<22} | {:<22} | {:>9} | {:>9} | {:>9} | {:>6} |",
        "payload", "transport", "p50", "p99", "max", "n"
    );
    println!(
        "|{:-<24}|{:-<24}|{:->11}|{:->11}|{:->11}|{:->8}|",
        "", "", "", "", "", ""
    );
    let bus = bench_bus(&a)?;
    let sock = bench_socket(&a)?;
    for (k, (name, _)) in SIZES.iter().enumerate() {
        for (t, r) in [
            ("prop3d bus (WaitSet)", &bus[k]),
            ("Unix socket (copy)", &sock[k]),
        ] {
            println!(
                "| {name:<22} | {t:<22} | {:>9.1} | {:>9.1} | {:>9.1} | {:>6} |",
                r.p50_us, r.p99_us, r.max_us, r.count
            );
        }
    }
    println!(
        "\nbus: 6 MB p50 / 64 B p50 = {:.2}; socket / bus at 6 MB (p50) = {:.1}",
        bus[2].p50_us / bus[0].p50_us,
        sock[2].p50_us / bus[2].p50_us
    );
    Ok(())
}
