#!/usr/bin/env python3
"""Writes the bad-input corpus of issue 16 (this folder) from nothing but the Python standard library.

Every file is one way a KITTI input can be wrong; `cases.tsv` says which reader meets it and what its
error must say. Read by shared/kitti/tests/bad_inputs.rs (every reader gives its named error) and
services/supervisor/tests/bad_inputs.rs (a replaying pipeline rejects and counts each one and keeps
serving the next frames). Re-run after a change: `python3 make.py` (the output is committed and
deterministic).
"""
import math
import os
import struct
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))


def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png(w: int, h: int, color_type: int, depth: int, rows: list, declared=None) -> bytes:
    """A PNG of the given rows (each a bytes object without the filter byte); `declared` overrides
    the IHDR's (width, height)."""
    dw, dh = declared or (w, h)
    ihdr = struct.pack(">IIBBBBB", dw, dh, depth, color_type, 0, 0, 0)
    raw = b"".join(b"\x00" + r for r in rows)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")


def image(w: int, h: int, channels: int) -> bytes:
    rows = [bytes(((x * 7 + y * 13 + c * 50) & 0xFF) for x in range(w) for c in range(channels)) for y in range(h)]
    return png(w, h, {1: 0, 3: 2, 4: 6}[channels], 8, rows)


def huge() -> bytes:
    """74 bytes whose header claims 20000 x 20000 RGB (1.2 GB decoded): a stored empty zlib block."""
    ihdr = struct.pack(">IIBBBBB", 20000, 20000, 8, 2, 0, 0, 0)
    idat = bytes([0x78, 0x01, 0x01, 0x00, 0x00, 0xFF, 0xFF, 0, 0, 0, 1])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def points(pts) -> bytes:
    return b"".join(struct.pack("<4f", *p) for p in pts)


LABEL = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"
CALIB = """P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
Tr_imu_to_velo: 9.999976e-01 7.553071e-04 -2.035826e-03 -8.086759e-01 -7.854027e-04 9.998898e-01 -1.482298e-02 3.195559e-01 2.024406e-03 1.482454e-02 9.998881e-01 -7.997231e-01
"""


def calib_with(key: str, value: str) -> str:
    return "".join((f"{key}: {value}\n" if l.startswith(key + ":") else l + "\n") for l in CALIB.splitlines())


def main() -> None:
    files = {
        # --- images (the source reads the header first, then decodes into the loan)
        "huge-20000x20000.png": huge(),
        "gray-64x32.png": image(64, 32, 1),
        "rgb-64x32.png": image(64, 32, 3),
        "rgb-32x32.png": image(32, 32, 3),
        "rgba-64x32.png": image(64, 32, 4),
        "gray16-64x32.png": png(64, 32, 0, 16, [bytes(128)] * 32),
        "truncated.png": image(64, 32, 3)[:60],
        "short-idat.png": png(64, 32, 2, 8, [bytes(64 * 3)] * 8, declared=(64, 32)),
        "bad-crc.png": image(64, 32, 3)[:29] + b"\x00\x00\x00\x00" + image(64, 32, 3)[33:],
        "not-a-png.png": b"this is a text file with a .png name\n",
        # --- Velodyne scans
        "empty.bin": b"",
        "all-nan.bin": points([(math.nan,) * 4] * 64),
        "all-inf.bin": points([(math.inf, -math.inf, math.inf, 0.5)] * 64),
        "length-20.bin": bytes(20),
        # --- labels (each file: a good line, then the bad one on line 2)
        "label-14-fields.txt": LABEL + "\n" + LABEL.rsplit(" ", 1)[0] + "\n",
        "label-not-a-number.txt": LABEL + "\n" + LABEL.replace("46.70", "46.7x0") + "\n",
        "label-unknown-type.txt": LABEL + "\n" + LABEL.replace("Car", "Dog") + "\n",
        "label-nan.txt": LABEL + "\n" + LABEL.replace("1.65", "nan") + "\n",
        "label-occluded-fraction.txt": LABEL + "\n" + LABEL.replace(" 0 -1.58", " 0.5 -1.58") + "\n",
        "result-no-score.txt": LABEL + " 0.9\n" + LABEL + "\n",
        # --- calibrations (the object layout's, from the shipped sample's 000107.txt)
        "calib-missing-p2.txt": "".join(l + "\n" for l in CALIB.splitlines() if not l.startswith("P2:")),
        "calib-p3-11-values.txt": calib_with("P3", " ".join(CALIB.splitlines()[3].split()[1:12])),
        "calib-not-a-number.txt": CALIB.replace("-3.395242e+02", "-3.39x242e+02"),
        "calib-inf.txt": CALIB.replace("-3.395242e+02", "inf"),
        "calib-no-colon.txt": CALIB.replace("R0_rect:", "R0_rect"),
        "calib-zero-focal.txt": calib_with("P2", "0 0 609.5593 44.85728 0 0 172.854 0.2163791 0 0 1 0.002745884"),
        "calib-singular-tr.txt": calib_with("Tr_velo_to_cam", " ".join(["0"] * 12)),
        "calib-odometry-no-p3.txt": "".join(l + "\n" for l in CALIB.splitlines()[:3]),
    }
    for name, data in files.items():
        with open(os.path.join(HERE, name), "wb") as f:
            f.write(data if isinstance(data, bytes) else data.encode())
    print(f"wrote {len(files)} files; huge-20000x20000.png is {len(files['huge-20000x20000.png'])} bytes")


if __name__ == "__main__":
    main()
