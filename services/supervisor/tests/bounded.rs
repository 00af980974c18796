//! Memory from a tiny file: a 74-byte PNG whose header claims 20000 x 20000 pixels is refused by the
//! source from its header, before anything is loaned or decoded, and counted as rejected in the ledger;
//! the frames after it keep flowing. The source's peak resident memory and the shared memory it maps
//! stay far below what the header asks for (2.4 GB for the pair).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{prefix, status_json};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repo")
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32(&body).to_be_bytes());
}

/// A valid PNG header for a `w` x `h` RGB image, with a token IDAT: what an attacker's file looks like.
fn huge_png(w: u32, h: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &ihdr);
    // zlib: a stored empty block, then its Adler-32 (1).
    chunk(
        &mut png,
        b"IDAT",
        &[0x78, 0x01, 0x01, 0x00, 0x00, 0xff, 0xff, 0, 0, 0, 1],
    );
    chunk(&mut png, b"IEND", &[]);
    png
}

/// Peak resident memory (VmHWM) and the shared memory mapped from /dev/shm, in bytes.
fn memory(pid: u32) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let hwm = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse::<u64>()
        .ok()?
        * 1024;
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).ok()?;
    let shm = maps
        .lines()
        .filter(|l| l.contains("/dev/shm/"))
        .filter_map(|l| {
            let (a, b) = l.split_whitespace().next()?.split_once('-')?;
            Some(u64::from_str_radix(b, 16).ok()? - u64::from_str_radix(a, 16).ok()?)
        })
        .sum();
    Some((hwm, shm))
}

#[test]
fn a_huge_png_header_is_refused_before_any_loan_and_counted() {
    let tmp = tempfile::tempdir().expect("tmp");
    let split = tmp.path().join("data/training");
    let sample = repo().join("deploy/sample/kitti/object/training");
    for d in ["image_2", "image_3", "calib"] {
        std::fs::create_dir_all(split.join(d)).expect("dir");
    }
    // 000000: the 20000 x 20000 pair; 000001: a real frame.
    let evil = huge_png(20_000, 20_000);
    assert!(evil.len() < 100, "{} bytes", evil.len());
    for d in ["image_2", "image_3"] {
        std::fs::write(split.join(d).join("000000.png"), &evil).expect("evil");
        std::fs::copy(
            sample.join(d).join("000107.png"),
            split.join(d).join("000001.png"),
        )
        .expect("real");
    }
    for id in ["000000", "000001"] {
        std::fs::copy(
            sample.join("calib/000107.txt"),
            split.join("calib").join(format!("{id}.txt")),
        )
        .expect("calib");
    }
    let cfg = tmp.path().join("p.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nmode = \"stereo\"\nstages = [\"source\", \"sink\"]\n\
             [source]\ndataset = \"{}\"\nlayout = \"object\"\nrate = \"5\"\nloop = true\n\
             max_frames = 8\n[sink]\nper_frame = false\n",
            tmp.path().join("data").display()
        ),
    )
    .expect("config");
    let run = tmp.path().join("run");
    let p = prefix("huge");
    let mut child = Command::new(env!("CARGO_BIN_EXE_prop3d"))
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--bus-prefix", &p])
        .env("PROP3D_RUN_DIR", &run)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("prop3d run");
    let (mut hwm, mut shm) = (0u64, 0u64);
    let end = Instant::now() + Duration::from_secs(120);
    while Instant::now() < end {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        let source = status_json(&run, &p).and_then(|s| {
            s["stages"]
                .as_array()?
                .iter()
                .find(|st| st["name"] == "source")?["pid"]
                .as_u64()
        });
        if let Some((h, m)) = source.and_then(|pid| memory(pid as u32)) {
            hwm = hwm.max(h);
            shm = shm.max(m);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().expect("wait");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    eprintln!(
        "source: peak RSS {} MiB, /dev/shm mapped {} MiB",
        hwm >> 20,
        shm >> 20
    );
    assert!(hwm > 0, "the source was never seen running:\n{stderr}");
    // The pair's header asks for 2 x 20000 x 20000 x 3 bytes = 2.4 GB.
    assert!(hwm < 200 << 20, "peak RSS {} MiB", hwm >> 20);
    assert!(shm < 200 << 20, "/dev/shm mapped {} MiB", shm >> 20);
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with("frames: published"))
        .unwrap_or_else(|| panic!("no ledger in:\n{stdout}"));
    assert!(
        line.starts_with("frames: published 8, received 4,") && line.contains("rejected 4"),
        "{line}"
    );
    assert!(
        stderr.contains("20000x20000 image, over [source] max_width x max_height 2048x1024"),
        "{stderr}"
    );
}
