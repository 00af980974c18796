#!/usr/bin/env python3
"""prop3d depth stage in Python: OpenCV StereoSGBM over the iceoryx2 0.10 bus (docs/wire.md).

A stand-in for the built-in depth stage (services/depth), written only against the wire contract: it
subscribes to `<prefix>prop3d/v1/source/stereo`, computes a disparity map with OpenCV's StereoSGBM,
back-projects it to a stereo point cloud (the built-in's crops, `[depth.cloud]`), and publishes one
`<prefix>prop3d/v1/depth/frame` per frame it takes, carrying the left image on. It publishes its
StageStats on the telemetry topic about once a second (the first one, once every port exists, is its
readiness) and reports every frame it drops on the ledger topic. Stereo mode only.

Run by the supervisor (`[stages.depth] exec = "..."` or `prop3d swap depth --exec "..."`), it reads
PROP3D_CONFIG, PROP3D_BUS_PREFIX and PROP3D_INSTANCE; by hand the flags --config, --bus-prefix and
--instance say the same. Needs Python >= 3.11 (tomllib), numpy, opencv-python-headless and iceoryx2==0.10.0
(scripts/setup-python-stage). Logs go to stderr; stdout stays the sink's.
"""

import argparse
import ctypes
import logging
import os
import signal
import sys
import time

import cv2
import iceoryx2 as iox2
import numpy as np

try:
    import tomllib
except ImportError:  # Python < 3.11
    tomllib = None

LOG = logging.getLogger("prop3d-depth-python")

# ---------------------------------------------------------------------------------------------------------
# Wire types: shared/frames/include/prop3d_frames.h, field for field. iceoryx2 compares each port's type
# name, size and alignment with the service's, so these must match the Rust definitions exactly; the
# type names are the Rust `#[type_name(...)]` ones.

MAX_STAMPS = 16
MAX_IMAGE_SIDE = 8192
MAX_CLOUD_POINTS = 1_000_000
MAX_LEDGER_ENTRIES = 1024
FRAME_LIVE = (1 << 64) - 1
END_OF_STREAM = 1
KNOWN_FLAGS = END_OF_STREAM

STAGE_SOURCE, STAGE_DEPTH, STAGE_SINK = 1, 2, 6
GRAY8, RGB8 = 1, 3
DEPTH_SOURCE_STEREO = 1
LEDGER_SKIPPED, LEDGER_REJECTED = 2, 3


def _named(name):
    """Class decorator: the iceoryx2 type name of a ctypes struct."""

    def wrap(cls):
        cls.type_name = staticmethod(lambda: name)
        return cls

    return wrap


@_named("prop3d.StageStamp.v2")
class StageStamp(ctypes.Structure):
    _fields_ = [
        ("stage", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("received_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
    ]


@_named("prop3d.FrameHeader.v2")
class FrameHeader(ctypes.Structure):
    _fields_ = [
        ("frame_id", ctypes.c_uint64),
        ("sample_id", ctypes.c_uint64),
        ("sensor_ts_ns", ctypes.c_uint64),
        ("capture_realtime_ns", ctypes.c_uint64),
        ("source_seq", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("n_stamps", ctypes.c_uint32),
        ("stamps", StageStamp * MAX_STAMPS),
    ]


@_named("prop3d.Calib.v2")
class Calib(ctypes.Structure):
    _fields_ = [
        ("p2", ctypes.c_double * 12),
        ("p3", ctypes.c_double * 12),
        ("r0_rect", ctypes.c_double * 9),
        ("tr_velo_to_cam", ctypes.c_double * 12),
    ]


@_named("prop3d.StereoFrame.v2")
class StereoHeader(ctypes.Structure):
    _fields_ = [
        ("frame", FrameHeader),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("format", ctypes.c_uint32),
        ("views", ctypes.c_uint32),
        ("calib", Calib),
    ]


@_named("prop3d.DepthFrame.v2")
class DepthHeader(ctypes.Structure):
    _fields_ = [
        ("frame", FrameHeader),
        ("source", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("n_stereo_points", ctypes.c_uint32),
        ("n_lidar_points", ctypes.c_uint32),
        ("image_format", ctypes.c_uint32),
        ("image_width", ctypes.c_uint32),
        ("image_height", ctypes.c_uint32),
        ("focal_px", ctypes.c_double),
        ("baseline_m", ctypes.c_double),
        ("calib", Calib),
    ]


@_named("prop3d.LedgerEntry.v2")
class LedgerEntry(ctypes.Structure):
    _fields_ = [
        ("first_seq", ctypes.c_uint64),
        ("end_seq", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("stage", ctypes.c_uint32),
    ]


@_named("prop3d.LedgerHeader.v2")
class LedgerHeader(ctypes.Structure):
    _fields_ = [("frame", FrameHeader), ("stage", ctypes.c_uint32), ("count", ctypes.c_uint32)]


@_named("prop3d.LedgerCounts.v2")
class LedgerCounts(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_uint64)
        for n in ("published", "received", "skipped", "lost", "rejected", "in_flight")
    ]


@_named("prop3d.StageStats.v2")
class StageStats(ctypes.Structure):
    _fields_ = [
        ("stage", ctypes.c_uint32),
        ("pid", ctypes.c_uint32),
        ("started_ns", ctypes.c_uint64),
        ("updated_ns", ctypes.c_uint64),
        ("frames_in", ctypes.c_uint64),
        ("frames_out", ctypes.c_uint64),
        ("skipped", ctypes.c_uint64),
        ("lost", ctypes.c_uint64),
        ("rejected", ctypes.c_uint64),
        ("duplicates", ctypes.c_uint64),
        ("errors", ctypes.c_uint64),
        ("busy_ns_total", ctypes.c_uint64),
        ("busy_ns_max", ctypes.c_uint64),
        ("ledger", LedgerCounts),
        ("instance", ctypes.c_uint8 * 32),
    ]


@_named("prop3d.StatsHeader.v2")
class StatsHeader(ctypes.Structure):
    _fields_ = [("frame", FrameHeader)]


# Sizes of the Rust types (size_of, align 8 for all of them): a mismatch is a bug here, found before
# iceoryx2 refuses the connection with a less telling message.
_SIZES = {
    StageStamp: 24,
    FrameHeader: 440,
    Calib: 360,
    StereoHeader: 816,
    DepthHeader: 848,
    LedgerEntry: 24,
    LedgerHeader: 448,
    StageStats: 176,
    StatsHeader: 440,
}
for _t, _n in _SIZES.items():
    assert ctypes.sizeof(_t) == _n and ctypes.alignment(_t) == 8, (_t, ctypes.sizeof(_t))

# ---------------------------------------------------------------------------------------------------------
# Topics and QoS (shared/bus/src/lib.rs `qos`, docs/wire.md "Services").

STEREO = "prop3d/v1/source/stereo"
DEPTH = "prop3d/v1/depth/frame"
TELEMETRY = "prop3d/v1/telemetry/stats"
LEDGER = "prop3d/v1/ledger/reports"

SUBSCRIBER_BUFFER = 2
SUBSCRIBER_BORROWED = 4
MAX_PUBLISHERS = 4
MAX_MANY_PUBLISHERS = 16  # telemetry and ledger: one per stage
MAX_SUBSCRIBERS = 8
MAX_NODES = 24
PUBLISHER_LOANS = 2
LEDGER_BUFFER = 64
LEDGER_HISTORY = 32
EVENT_MAX_NOTIFIERS = 16
EVENT_MAX_LISTENERS = 8

TICK = iox2.Duration.from_millis(200)
STATS_PERIOD_NS = 1_000_000_000
WARN_EVERY = 100


def now_ns():
    """CLOCK_MONOTONIC in ns: the clock of every stamp."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class Topic:
    """The two iceoryx2 services of a topic, opened with exactly the settings every prop3d process uses."""

    def __init__(self, node, prefix, name, header, elem):
        full = prefix + name
        many = name in (TELEMETRY, LEDGER)
        history, buffer = (LEDGER_HISTORY, LEDGER_BUFFER) if name == LEDGER else (0, SUBSCRIBER_BUFFER)
        self.name = full
        self.elem = elem
        self.service = (
            node.service_builder(iox2.ServiceName.new(full))
            .publish_subscribe(iox2.Slice[elem])
            .user_header(header)
            .enable_safe_overflow(True)
            .history_size(history)
            .subscriber_max_buffer_size(buffer)
            .subscriber_max_borrowed_samples(SUBSCRIBER_BORROWED)
            .max_publishers(MAX_MANY_PUBLISHERS if many else MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
        )
        self.event = (
            node.service_builder(iox2.ServiceName.new(full + "/event"))
            .event()
            .max_notifiers(EVENT_MAX_NOTIFIERS)
            .max_listeners(EVENT_MAX_LISTENERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
        )


class Pub:
    """A publisher that numbers its messages (`seq`), stamps them and wakes the subscribers."""

    def __init__(self, topic, initial_len):
        self.topic = topic
        self.publisher = (
            topic.service.publisher_builder()
            .initial_max_slice_len(max(1, initial_len))
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .max_loaned_samples(PUBLISHER_LOANS)
            .create()
        )
        self.notifier = topic.event.notifier_builder().create()
        self.seq = 0

    def publish(self, header, n, fill, received_ns):
        """Loans exactly `n` elements, lets `fill(mem)` write all of them in place (`mem`: a ctypes array
        over the shared memory, no copy), then sets `seq`, appends this stage's stamp to `header` and
        sends it."""
        sample = self.publisher.loan_slice_uninit(n)
        if n:
            fill((self.topic.elem * n).from_address(sample.payload_ptr))
        frame = header.frame
        frame.seq = self.seq
        i = min(frame.n_stamps, MAX_STAMPS - 1)
        frame.stamps[i] = StageStamp(STAGE_DEPTH, 0, received_ns, now_ns())
        frame.n_stamps = i + 1
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
        sample.assume_init().send()
        self.seq += 1
        try:
            self.notifier.notify()
        except Exception as e:  # the sample is delivered; a subscriber wakes at its next tick
            LOG.debug("notify failed on %s: %s", self.topic.name, e)

    def close(self):
        self.notifier.delete()
        self.publisher.delete()


# ---------------------------------------------------------------------------------------------------------
# Drop reports for the sink's ledger (shared/bus/src/ledger.rs): runs of source_seq, coalesced.


class DropLog:
    def __init__(self):
        self.runs = []  # [first_seq, end_seq, kind]

    def report(self, first, end, kind):
        if end <= first:
            return
        if self.runs:
            last = self.runs[-1]
            if last[2] == kind and first <= last[1] and end >= last[0]:
                last[0], last[1] = min(last[0], first), max(last[1], end)
                return
        self.runs.append([first, end, kind])

    def frame(self, frame, kind):
        self.report(frame.source_seq, frame.source_seq + 1, kind)


def frame_header_sound(f):
    """FrameHeader::validate: stamps and flags."""
    if f.n_stamps > MAX_STAMPS or f.flags & ~KNOWN_FLAGS:
        return False
    for s in f.stamps[: f.n_stamps]:
        if not STAGE_SOURCE <= s.stage <= STAGE_SINK or s.published_ns < s.received_ns:
            return False
    return True


def stereo_problem(h, payload_len):
    """Message::validate for StereoFrame: why the message is malformed, or None."""
    if not frame_header_sound(h.frame):
        return "frame header: stamps or flags"
    if not (1 <= h.width <= MAX_IMAGE_SIDE and 1 <= h.height <= MAX_IMAGE_SIDE):
        return f"size {h.width}x{h.height} out of 1..=8192"
    if h.format not in (GRAY8, RGB8):
        return f"format {h.format}"
    c = h.calib
    vals = list(c.p2) + list(c.p3) + list(c.r0_rect) + list(c.tr_velo_to_cam)
    if not all(np.isfinite(vals)):
        return "calibration not finite"
    if c.p2[0] <= 0.0:
        return "calib.p2[0]: focal length <= 0"
    if (c.p2[3] - c.p3[3]) / c.p2[0] <= 0.0:
        return "calib.p3: no positive stereo baseline"
    if h.views > 2:
        return f"views {h.views}"
    image = h.width * h.height * h.format
    expected = image if h.views == 1 else 2 * image
    if payload_len != expected:
        return f"payload {payload_len} bytes, the header says {expected}"
    return None


class StereoSub:
    """Subscriber on the stereo topic with the bus's rules (shared/bus/src/lib.rs `Sub`): validates every
    message, drops duplicate frame ids, counts samples overwritten in the buffer (a gap in a publisher's
    `seq`) and reports their source frames skipped, and keeps only the newest frame."""

    def __init__(self, topic, drops):
        self.topic = topic
        self.subscriber = topic.service.subscriber_builder().create()
        self.listener = topic.event.listener_builder().create()
        self.drops = drops
        self.last_frame = None
        self.last_seq = {}  # publisher id -> (seq, source_seq)
        self.accepted = self.skipped = self.overwritten = self.rejected = self.duplicates = 0

    def _receive(self):
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return None
            received_ns = now_ns()
            h = sample.user_header().contents
            n = sample.header.number_of_elements
            why = stereo_problem(h, n)
            if why is not None:
                self.rejected += 1
                if frame_header_sound(h.frame):
                    self.drops.frame(h.frame, LEDGER_REJECTED)
                if self.rejected % WARN_EVERY == 1:
                    LOG.warning("dropped a malformed stereo message (%d so far): %s", self.rejected, why)
                sample.delete()
                continue
            f = h.frame
            pub = sample.header.publisher_id.value
            last = self.last_seq.get(pub)
            if last is not None and f.seq > last[0] + 1:
                self.overwritten += f.seq - last[0] - 1
                # Overwritten in our buffer while we were busy: newest-wins by design.
                if f.source_seq > last[1] + 1:
                    self.drops.report(last[1] + 1, f.source_seq, LEDGER_SKIPPED)
            self.last_seq[pub] = (f.seq, f.source_seq)
            if len(self.last_seq) > 4:
                self.last_seq.pop(next(iter(self.last_seq)))
            if self.last_frame is not None and f.frame_id <= self.last_frame:
                self.duplicates += 1
                sample.delete()
                continue
            self.last_frame = f.frame_id
            self.accepted += 1
            return sample, received_ns

    def receive_newest(self):
        """The newest valid new sample and when it was taken; older ones are skipped and reported."""
        newest = None
        while True:
            r = self._receive()
            if r is None:
                return newest
            if newest is not None:
                self.skipped += 1
                self.drops.frame(newest[0].user_header().contents.frame, LEDGER_SKIPPED)
                newest[0].delete()
            newest = r

    def close(self):
        self.listener.delete()
        self.subscriber.delete()


# ---------------------------------------------------------------------------------------------------------
# Configuration: the pipeline file's [depth] and [pipeline] sections, with the built-in's defaults
# (services/depth/src/config.rs, cloud.rs).


def load_config(path):
    if not path:
        return {}
    if tomllib is None:
        raise SystemExit("prop3d_depth.py: reading the config needs Python >= 3.11 (tomllib)")
    with open(path, "rb") as f:
        return tomllib.load(f)


class Settings:
    def __init__(self, cfg):
        depth = cfg.get("depth", {})
        pipeline = cfg.get("pipeline", {})
        mode = depth.get("mode") or pipeline.get("mode", "stereo")
        if mode != "stereo":
            where = "[depth] mode" if depth.get("mode") else "[pipeline] mode"
            raise SystemExit(
                f"prop3d_depth.py: stereo mode only; {where} is {mode!r} (use the built-in depth stage)"
            )
        cloud = depth.get("cloud", {})
        self.min_depth_m = float(cloud.get("min_depth_m", 0.5))
        self.max_depth_m = float(cloud.get("max_depth_m", 80.0))
        self.min_y_m = float(cloud.get("min_y_m", -3.0))
        self.max_y_m = float(cloud.get("max_y_m", 2.5))
        self.subsample = max(1, int(cloud.get("subsample", 1)))
        self.max_width = int(depth.get("width", 2048))
        self.max_height = int(depth.get("height", 1024))
        sgm = depth.get("sgm", {})
        nd = int(sgm.get("num_disparities", 128))
        if nd <= 0 or nd % 16:
            raise SystemExit(
                f"prop3d_depth.py: [depth.sgm] num_disparities = {nd}: StereoSGBM needs a multiple of 16"
            )
        self.num_disparities = nd
        self.lr_max_diff = int(sgm.get("lr_max_diff", 1))
        self.speckle_size = int(sgm.get("speckle_size", 400))
        self.speckle_range = float(sgm.get("speckle_range", 2.0))
        self.uniqueness = int(sgm.get("uniqueness", 10))


# ---------------------------------------------------------------------------------------------------------
# The per-frame work.


class Depth:
    """StereoSGBM and the back-projection, with the built-in's conventions: disparity <= 0 is invalid
    (-1), points are x, y, z, intensity (grey / 255) in rectified camera coordinates, cropped by
    `[depth.cloud]`, row-major."""

    BLOCK = 5

    def __init__(self, s):
        self.s = s
        b = self.BLOCK
        self.sgbm = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=s.num_disparities,
            blockSize=b,
            P1=8 * b * b,
            P2=32 * b * b,
            disp12MaxDiff=s.lr_max_diff,
            uniquenessRatio=s.uniqueness,
            speckleWindowSize=s.speckle_size,
            speckleRange=max(1, int(round(s.speckle_range))),
            preFilterCap=63,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )
        self.grid = None
        self.calib_key = None

    def _projector(self, calib, w, h):
        key = (tuple(calib.p2), tuple(calib.p3), w, h)
        if key != self.calib_key:
            p2 = np.array(calib.p2, dtype=np.float64).reshape(3, 4)
            m_inv = np.linalg.inv(p2[:, :3])
            fx = p2[0, 0]
            baseline = (calib.p2[3] - calib.p3[3]) / fx
            self.fb = np.float32(fx * baseline)
            self.a_u, self.a_v, self.a_1 = (m_inv[:, i].astype(np.float32) for i in range(3))
            self.c = (-m_inv @ p2[:, 3]).astype(np.float32)
            step = self.s.subsample
            v, u = np.mgrid[0:h:step, 0:w:step]
            self.grid = (u.astype(np.float32).ravel(), v.astype(np.float32).ravel(), (v * w + u).ravel())
            self.calib_key = key
        return self.grid

    def compute(self, h, payload):
        """Disparity (h x w, float32), points (n x 4, float32) and the left image bytes of a valid pair."""
        w, ht, ch = h.width, h.height, h.format
        n_img = w * ht * ch
        left = payload[:n_img].reshape(ht, w, ch)
        right = payload[n_img : 2 * n_img].reshape(ht, w, ch)
        if ch == RGB8:
            gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
            gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        else:
            gl, gr = left[:, :, 0], right[:, :, 0]
        raw = self.sgbm.compute(np.ascontiguousarray(gl), np.ascontiguousarray(gr))
        disp = raw.astype(np.float32) * np.float32(1.0 / 16.0)
        disp[raw <= 0] = -1.0
        u, v, idx = self._projector(h.calib, w, ht)
        d = disp.ravel()[idx]
        ok = d > 0
        u, v, d, g = u[ok], v[ok], d[ok], gl.ravel()[idx[ok]]
        z_w = self.fb / d
        pts = np.empty((d.size, 4), dtype=np.float32)
        for i in range(3):
            pts[:, i] = z_w * (self.a_u[i] * u + self.a_v[i] * v + self.a_1[i]) + self.c[i]
        pts[:, 3] = g.astype(np.float32) * np.float32(1.0 / 255.0)
        s = self.s
        keep = (
            (pts[:, 2] >= s.min_depth_m)
            & (pts[:, 2] <= s.max_depth_m)
            & (pts[:, 1] >= s.min_y_m)
            & (pts[:, 1] <= s.max_y_m)
            & np.isfinite(pts[:, 0])
        )
        pts = pts[keep][:MAX_CLOUD_POINTS]
        return disp, pts, payload[:n_img]


def depth_header(stereo, disp, pts):
    h = DepthHeader()
    ctypes.memmove(ctypes.byref(h.frame), ctypes.byref(stereo.frame), ctypes.sizeof(FrameHeader))
    h.source = DEPTH_SOURCE_STEREO
    h.height, h.width = disp.shape
    h.n_stereo_points = len(pts)
    h.n_lidar_points = 0
    h.image_format = stereo.format
    h.image_width, h.image_height = stereo.width, stereo.height
    c = stereo.calib
    h.focal_px = c.p2[0]
    h.baseline_m = (c.p2[3] - c.p3[3]) / c.p2[0]
    ctypes.memmove(ctypes.byref(h.calib), ctypes.byref(c), ctypes.sizeof(Calib))
    return h


# ---------------------------------------------------------------------------------------------------------
# The stage.

STOP = False


def _on_terminate(_sig, _frame):
    global STOP
    STOP = True


class Stage:
    def __init__(self, prefix, instance, settings):
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new("prop3d-depth-python"))
            # Our own SIGTERM/SIGINT handling (as prop3d's stages): the stage finishes its frame first.
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        self.drops = DropLog()
        self.settings = settings
        self.depth = Depth(settings)
        stereo = Topic(self.node, prefix, STEREO, StereoHeader, ctypes.c_uint8)
        depth = Topic(self.node, prefix, DEPTH, DepthHeader, ctypes.c_float)
        telemetry = Topic(self.node, prefix, TELEMETRY, StatsHeader, StageStats)
        ledger = Topic(self.node, prefix, LEDGER, LedgerHeader, LedgerEntry)
        self.sub = StereoSub(stereo, self.drops)
        # Sized as the built-in's (KITTI frame, disparity + points + image); grows by powers of two.
        self.out = Pub(depth, 1242 * 375 * 6 + 4 * 120_000)
        self.stats_pub = Pub(telemetry, 1)
        self.ledger_pub = Pub(ledger, MAX_LEDGER_ENTRIES)
        self.stats = StageStats()
        self.stats.stage = STAGE_DEPTH
        self.stats.pid = os.getpid()
        self.stats.started_ns = now_ns()
        name = instance.encode()[:31]
        ctypes.memmove(self.stats.instance, name, len(name))
        self.stage_rejected = 0
        self.last_stats_ns = 0
        self.waitset = (
            iox2.WaitSetBuilder.new()
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        self.guard = self.waitset.attach_notification(self.sub.listener)

    # -- reports -----------------------------------------------------------------------------------------

    def flush_ledger(self):
        while self.drops.runs:
            runs = self.drops.runs[:MAX_LEDGER_ENTRIES]
            self.drops.runs = self.drops.runs[MAX_LEDGER_ENTRIES:]
            now = now_ns()
            h = LedgerHeader()
            h.frame.frame_id, h.frame.sample_id, h.frame.sensor_ts_ns = now, FRAME_LIVE, now
            h.stage, h.count = STAGE_DEPTH, len(runs)

            def fill(mem, runs=runs):
                for i, (first, end, kind) in enumerate(runs):
                    mem[i] = LedgerEntry(first, end, kind, STAGE_DEPTH)

            try:
                self.ledger_pub.publish(h, len(runs), fill, now)
            except Exception as e:
                LOG.warning("ledger report not sent: %s", e)
                return

    def publish_stats(self, force=False):
        self.flush_ledger()
        now = now_ns()
        if not force and now - self.last_stats_ns < STATS_PERIOD_NS:
            return
        self.last_stats_ns = now
        s, sub = self.stats, self.sub
        s.updated_ns = now
        s.frames_in = sub.accepted
        # A processing stage skips what was overwritten in its buffer (newest wins); only the sink loses.
        s.skipped = sub.skipped + sub.overwritten
        s.lost = 0
        s.rejected = sub.rejected + self.stage_rejected
        s.duplicates = sub.duplicates
        s.frames_out = self.out.seq
        h = StatsHeader()
        h.frame.frame_id, h.frame.sample_id, h.frame.sensor_ts_ns = now, FRAME_LIVE, now

        def fill(mem):
            mem[0] = s

        try:
            self.stats_pub.publish(h, 1, fill, now)
        except Exception as e:
            LOG.debug("telemetry publish failed: %s", e)

    # -- frames ------------------------------------------------------------------------------------------

    def reject(self, frame, why):
        self.stage_rejected += 1
        self.drops.frame(frame, LEDGER_REJECTED)
        if self.stage_rejected % WARN_EVERY == 1:
            LOG.warning("frame %d dropped (%d so far): %s", frame.frame_id, self.stage_rejected, why)

    def process(self, sample, received_ns):
        t0 = now_ns()
        h = sample.user_header().contents
        s = self.settings
        if h.views == 1:
            return self.reject(h.frame, "views 1: stereo matching needs the right image")
        if h.width > s.max_width or h.height > s.max_height:
            return self.reject(
                h.frame,
                f"{h.width}x{h.height} pair, larger than [depth] width x height = "
                f"{s.max_width}x{s.max_height}",
            )
        payload = np.frombuffer(sample.payload().as_memory_view(), dtype=np.uint8)
        disp, pts, image = self.depth.compute(h, payload)
        header = depth_header(h, disp, pts)
        n_disp, n_pts, n_img = disp.size, pts.size, image.size
        n = n_disp + n_pts + (n_img + 3) // 4

        def fill(mem):
            a = np.ctypeslib.as_array(mem)
            a[:n_disp] = disp.ravel()
            a[n_disp : n_disp + n_pts] = pts.ravel()
            tail = a[n_disp + n_pts :].view(np.uint8)
            tail[:n_img] = image
            tail[n_img:] = 0

        try:
            self.out.publish(header, n, fill, received_ns)
        except Exception as e:
            self.stats.errors += 1
            self.drops.frame(h.frame, LEDGER_REJECTED)
            LOG.error("frame %d: publish failed: %s", h.frame.frame_id, e)
            return
        busy = now_ns() - t0
        self.stats.busy_ns_total += busy
        self.stats.busy_ns_max = max(self.stats.busy_ns_max, busy)

    def run(self):
        # Readiness: every port exists, so the first StageStats may go out.
        self.publish_stats(force=True)
        LOG.info(
            "depth ready (python, StereoSGBM, %d disparities, pid %d, bus %r)",
            self.settings.num_disparities,
            os.getpid(),
            self.sub.topic.name,
        )
        while not STOP:
            self.waitset.wait_and_process_with_timeout(TICK)
            if STOP:
                break
            self.sub.listener.try_wait()
            r = self.sub.receive_newest()
            if r is not None:
                # What the receive dropped goes to the ledger before the frame's work.
                self.flush_ledger()
                sample, received_ns = r
                try:
                    self.process(sample, received_ns)
                finally:
                    sample.delete()
            self.publish_stats()
        self.publish_stats(force=True)
        LOG.info("depth stopped: %d frames published, %d rejected", self.out.seq, self.stats.rejected)

    def close(self):
        self.guard.delete()
        self.sub.close()
        self.out.close()
        self.stats_pub.close()
        self.ledger_pub.close()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--config", default=os.environ.get("PROP3D_CONFIG"), help="pipeline TOML (PROP3D_CONFIG)"
    )
    p.add_argument("--bus-prefix", default=None, help="service-name prefix (PROP3D_BUS_PREFIX)")
    p.add_argument("--instance", default=os.environ.get("PROP3D_INSTANCE", "depth"), help="name in status")
    a = p.parse_args(argv)
    logging.basicConfig(
        stream=sys.stderr,
        level=logging.DEBUG if os.environ.get("RUST_LOG", "").startswith("debug") else logging.INFO,
        format="%(asctime)s %(levelname)s prop3d-depth-python: %(message)s",
    )
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    cfg = load_config(a.config)
    # The flag, else the supervisor's choice (PROP3D_BUS_PREFIX, always set by it, even when empty), else
    # the file's [pipeline] bus_prefix.
    prefix = a.bus_prefix
    if prefix is None:
        prefix = os.environ.get("PROP3D_BUS_PREFIX")
    if prefix is None:
        prefix = cfg.get("pipeline", {}).get("bus_prefix") or ""
    settings = Settings(cfg)
    threads = os.environ.get("RAYON_NUM_THREADS")
    if threads:
        cv2.setNumThreads(int(threads))
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _on_terminate)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    stage = Stage(prefix, a.instance, settings)
    try:
        stage.run()
    finally:
        stage.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
