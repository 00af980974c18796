//! Velodyne scans: little-endian f32 `x y z reflectance` records, Velodyne frame.

use crate::error::{KittiError, Result, io_err};
use std::path::Path;

/// Number of points in a Velodyne file (from its length), error if the length is not a multiple of 16.
pub fn velodyne_point_count(path: &Path) -> Result<usize> {
    let len = std::fs::metadata(path).map_err(io_err(path))?.len();
    if len % 16 != 0 {
        return Err(KittiError::VelodyneLength {
            path: path.to_path_buf(),
            len,
        });
    }
    Ok((len / 16) as usize)
}

/// Reads a Velodyne `.bin` scan into `dst` (cleared first; reuse it across frames to avoid reallocation).
/// Returns the number of points. A scan without one finite point (an empty file, all NaN) is an error,
/// [`KittiError::NoFinitePoint`].
pub fn read_velodyne_into(path: &Path, dst: &mut Vec<[f32; 4]>) -> Result<usize> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    parse_velodyne_into(path, &bytes, dst)
}

/// Parses the bytes of a Velodyne `.bin` scan into `dst` (cleared first), as [`read_velodyne_into`]
/// does with a file's contents; `path` names the scan in errors.
pub fn parse_velodyne_into(path: &Path, bytes: &[u8], dst: &mut Vec<[f32; 4]>) -> Result<usize> {
    if !bytes.len().is_multiple_of(16) {
        return Err(KittiError::VelodyneLength {
            path: path.to_path_buf(),
            len: bytes.len() as u64,
        });
    }
    dst.clear();
    dst.reserve(bytes.len() / 16);
    for rec in bytes.chunks_exact(16) {
        let f = |i: usize| f32::from_le_bytes([rec[i], rec[i + 1], rec[i + 2], rec[i + 3]]);
        dst.push([f(0), f(4), f(8), f(12)]);
    }
    if !dst
        .iter()
        .any(|p| p[0].is_finite() && p[1].is_finite() && p[2].is_finite())
    {
        return Err(KittiError::NoFinitePoint {
            path: path.to_path_buf(),
            points: dst.len(),
        });
    }
    Ok(dst.len())
}

/// Reads a Velodyne `.bin` scan.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    let mut v = Vec::new();
    read_velodyne_into(path, &mut v)?;
    Ok(v)
}

/// Writes points as a Velodyne `.bin` file (little-endian f32 records).
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    let mut bytes = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in p {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(path, bytes).map_err(io_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_bad_length() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("s.bin");
        let pts = [[1.0f32, -2.0, 3.5, 0.25], [10.0, 0.0, -1.7, 0.9]];
        write_velodyne(&p, &pts).expect("write");
        assert_eq!(read_velodyne(&p).expect("read"), pts.to_vec());
        assert_eq!(velodyne_point_count(&p).expect("count"), 2);
        std::fs::write(&p, [0u8; 20]).expect("write");
        let e = read_velodyne(&p).expect_err("20 bytes");
        assert!(matches!(e, KittiError::VelodyneLength { len: 20, .. }));
        assert!(velodyne_point_count(&p).is_err());
        // Nothing finite to use: empty, or every point NaN or infinite.
        for pts in [
            vec![],
            vec![[f32::NAN, 0.0, 0.0, 1.0], [1.0, f32::INFINITY, 2.0, 0.5]],
        ] {
            write_velodyne(&p, &pts).expect("write");
            let e = read_velodyne(&p).expect_err("no finite point");
            assert!(
                matches!(e, KittiError::NoFinitePoint { points, .. } if points == pts.len()),
                "{e}"
            );
            assert!(e.to_string().contains("s.bin: no finite point"), "{e}");
        }
        // One finite point is enough (the others are dropped by the cloud's crop).
        write_velodyne(&p, &[[f32::NAN, 0.0, 0.0, 1.0], [5.0, 1.0, -1.5, 0.2]]).expect("write");
        assert_eq!(read_velodyne(&p).expect("one finite").len(), 2);
    }
}
