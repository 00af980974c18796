//! Greedy non-maximum suppression on the proposals' 2D boxes (paper Sec. 3.2: "we perform NMS in 2D as it
//! achieves similar recall as NMS in 3D while being much faster"; delta = 0.75).
//!
//! Candidates arrive best first; a candidate is kept iff its 2D IoU with every kept box is below `delta`.
//! For `delta > 1/2`, two boxes with IoU >= delta have centres closer than `(1 - delta) * w` in x and
//! `(1 - delta) * h` in y for the width/height of *either* box (the intersection is at least `delta` times
//! either area, so its width is at least `delta * max(w1, w2)`, and it is at most `(w1 + w2)/2 - |dx|`);
//! [`Nms`] buckets kept boxes so that a query visits only boxes that can pass that test.
//! [`nms_reference`] is the quadratic oracle.
//!
//! The IoU value is `prop3d_geometry::iou2d` (the one definition of the workspace); the hot loop tests
//! `iou2d(a, b) >= delta` in the division-free form of [`iou_at_least`].

const NONE: u32 = u32::MAX;

/// Greedy NMS state for up to `capacity` kept boxes. Allocated once.
///
/// For `delta > 1/2`, IoU >= delta needs `delta <= w2/w1 <= 1/delta` (same for heights) and centres
/// closer than `(1 - delta) * w` in x, `(1 - delta) * h` in y, for the width/height of either box.
/// Sizes are binned on a log scale with step `ln(1/delta)`, so matching sizes are at most one bin apart.
/// A kept box is inserted into its own size bin and the 8 neighbouring ones; in each, at the centre cell
/// of that bin's grid, whose cell is `(1 - delta)` times the bin's largest width/height. A candidate then
/// only visits its own size bin, the 3 x 3 cells around its centre: a handful of short lists, looked up
/// in an open-addressing hash table. For `delta <= 1/2` every kept box is checked.
#[derive(Debug)]
pub struct Nms {
    bins: NmsBins,
    lists: NmsLists,
}

/// The state of an [`Nms`]: its kept boxes and their bucket lists. Split from the bins
/// ([`Nms::split`]) so that one thread can offer to the lists while another computes queries from
/// the same bins.
#[derive(Debug)]
pub struct NmsLists {
    capacity: usize,
    /// Hash buckets, direct-mapped, no keys: bucket `hash(cell)` heads the list of the kept boxes
    /// inserted under every cell hashing there (`NONE` = empty). Cells that share a bucket only add
    /// boxes to a list, and a list holding more boxes than the cell's can only add IoU tests, never
    /// miss a suppressor; a probe is one read from a u32 array that stays in L2.
    heads: Vec<u32>,
    /// `64 - log2(heads.len())`: the bucket is the top bits of a multiplicative hash.
    shift: u32,
    /// List nodes: the kept box's index in `boxes` and the next node. 8 bytes, so that the heads, the
    /// nodes and the boxes of 2000 kept boxes (~300 KB) stay in L2; a walk's box reads hit `boxes`,
    /// which is small enough for L1.
    nodes: Vec<Node>,
    boxes: Vec<[f32; 4]>,
}

/// The size bins and cell grids of an [`Nms`], without its state: what a query needs, so that the
/// queries of a batch can be computed in parallel ([`NmsBins::query`]) while an earlier batch is being
/// offered, leaving only the list walks on the sequential path.
#[derive(Debug, Clone)]
pub struct NmsBins {
    delta: f32,
    log_step: f32,
    /// `cell_size(b)` for `b` in `BIN_MIN..BIN_MIN + cell_sizes.len()`.
    cell_sizes: Vec<f32>,
    /// Lower edge of every size bin: `bin_lo[i] = exp((BIN_MIN + i) * log_step)`.
    bin_lo: Vec<f32>,
    /// Per binary exponent and top [`SUB_BITS`] mantissa bits of a side (its bits `>> (23 -
    /// SUB_BITS)`), the highest bin whose lower edge is at most the smallest float with those bits: the
    /// search for a side's bin starts there.
    exp_bin: Vec<u16>,
}

/// Where a box's query starts: its size bins and its centre cell in that bins' grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Query {
    bw: i32,
    bh: i32,
    cx: i32,
    cy: i32,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    kept: u32,
    next: u32,
}

/// Smallest size bin with a precomputed cell size (sides below 1 px share the bins around 0).
const BIN_MIN: i32 = -64;

/// Number of size bins with a precomputed cell size and lower edge.
const N_BINS: i32 = 160;

/// Mantissa bits of a side that, with its exponent, index the start of its size-bin search.
const SUB_BITS: u32 = 5;

/// `floor(x) as i32` without libm (the build's baseline x86-64 has no SSE4.1 `roundss`).
#[inline]
fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}

impl NmsBins {
    /// The bins and grids of an [`Nms`] with threshold `delta` (the same as `Nms::new(delta, ..)`'s).
    pub fn new(delta: f32) -> Self {
        let log_step = if delta > 0.5 {
            (1.0 / delta).ln()
        } else {
            f32::INFINITY
        };
        let (cell_sizes, bin_lo, exp_bin) = if log_step.is_finite() {
            let cell: Vec<f32> = (BIN_MIN..BIN_MIN + N_BINS)
                .map(|b| (1.0 - delta) * ((b + 1) as f32 * log_step).exp())
                .collect();
            let lo: Vec<f32> = (BIN_MIN..BIN_MIN + N_BINS)
                .map(|b| (b as f32 * log_step).exp())
                .collect();
            let eb = (0..1u32 << (8 + SUB_BITS))
                .map(|k| {
                    let p = f32::from_bits(k << (23 - SUB_BITS));
                    lo.iter().rposition(|&l| l <= p).unwrap_or(0) as u16
                })
                .collect();
            (cell, lo, eb)
        } else {
            (Vec::new(), Vec::new(), Vec::new())
        };
        Self {
            delta,
            log_step,
            cell_sizes,
            bin_lo,
            exp_bin,
        }
    }

    /// Size bin of a side: the highest `b` with `exp(b * log_step) <= side` (clamped to the table),
    /// found from the side's exponent and top mantissa bits and at most one step up the bins' lower
    /// edges (a table entry spans 1/32 octave, less than a bin for any delta below 0.97; a bin spans
    /// 0.42 octave at delta 0.75), instead of a logarithm. The step is an add, not a branch: the loop
    /// after it only runs for delta >= 0.97.
    #[inline(always)]
    fn size_bin(&self, side: f32) -> i32 {
        let side = side.max(1e-3);
        let k = (side.to_bits() >> (23 - SUB_BITS)) as usize & ((1 << (8 + SUB_BITS)) - 1);
        let mut i = self.exp_bin[k] as usize;
        let n = self.bin_lo.len();
        i += (i + 1 < n && self.bin_lo[(i + 1).min(n - 1)] <= side) as usize;
        while i + 1 < n && self.bin_lo[i + 1] <= side {
            i += 1;
        }
        (i as i32 + BIN_MIN).clamp(BIN_MIN + 1, BIN_MIN + N_BINS - 2)
    }

    /// Cell size of size bin `b`: `(1 - delta)` times the bin's largest side.
    #[inline(always)]
    fn cell_size(&self, b: i32) -> f32 {
        self.cell_sizes[(b - BIN_MIN) as usize]
    }

    /// The query of box `b` (any box; [`Nms::offer_query`] rejects degenerate ones). Pure, so a batch's
    /// queries can be computed in parallel.
    #[inline(always)]
    pub fn query(&self, b: &[f32; 4]) -> Query {
        if !self.log_step.is_finite() {
            return Query {
                bw: 0,
                bh: 0,
                cx: 0,
                cy: 0,
            };
        }
        let (w, h) = (b[2] - b[0], b[3] - b[1]);
        let (mx, my) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
        let (bw, bh) = (self.size_bin(w), self.size_bin(h));
        let (sx, sy) = (self.cell_size(bw), self.cell_size(bh));
        Query {
            bw,
            bh,
            cx: ifloor(mx / sx),
            cy: ifloor(my / sy),
        }
    }
}

impl Nms {
    pub fn new(delta: f32, capacity: usize, _width: u32, _height: u32) -> Self {
        // About 1-2 buckets per inserted node (9 per kept box): a shared bucket only lengthens a list.
        let n_heads = (capacity * 9).next_power_of_two().max(64);
        Self {
            bins: NmsBins::new(delta),
            lists: NmsLists {
                capacity,
                heads: vec![NONE; n_heads],
                shift: 64 - n_heads.trailing_zeros(),
                nodes: Vec::with_capacity(capacity * 9),
                boxes: Vec::with_capacity(capacity),
            },
        }
    }

    /// Forgets every kept box.
    pub fn clear(&mut self) {
        self.lists.clear();
    }

    /// Number of kept boxes.
    pub fn kept(&self) -> usize {
        self.lists.kept()
    }

    pub fn is_full(&self) -> bool {
        self.lists.is_full()
    }

    /// The size bins and cell grids (for [`NmsBins::query`]).
    pub fn bins(&self) -> &NmsBins {
        &self.bins
    }

    /// The bins (shared) and the lists (to offer to), borrowed apart.
    pub fn split(&mut self) -> (&NmsBins, &mut NmsLists) {
        (&self.bins, &mut self.lists)
    }

    /// Offers the next-best box; returns whether it was kept.
    pub fn offer(&mut self, b: [f32; 4]) -> bool {
        let q = self.bins.query(&b);
        self.lists.offer_query(&self.bins, b, q)
    }
}

impl NmsLists {
    /// Forgets every kept box.
    pub fn clear(&mut self) {
        self.heads.fill(NONE);
        self.nodes.clear();
        self.boxes.clear();
    }

    /// Number of kept boxes.
    pub fn kept(&self) -> usize {
        self.boxes.len()
    }

    pub fn is_full(&self) -> bool {
        self.boxes.len() >= self.capacity
    }

    #[inline]
    fn key(bw: i32, bh: i32, cx: i32, cy: i32) -> u64 {
        ((bw as u16 as u64) << 48)
            | ((bh as u16 as u64) << 32)
            | ((cx as u16 as u64) << 16)
            | (cy as u16 as u64)
    }

    /// Bucket of a cell key: Fibonacci hashing, the top bits of the product, which depend on every
    /// bit of the key.
    #[inline]
    fn bucket(&self, key: u64) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize
    }

    fn push(&mut self, key: u64, kept: u32) {
        let i = self.bucket(key);
        let node = self.nodes.len() as u32;
        self.nodes.push(Node {
            kept,
            next: self.heads[i],
        });
        self.heads[i] = node;
    }

    /// [`Nms::offer`] with the box's query computed beforehand: `bins` are the ones [`Nms::split`]
    /// returned with these lists, and `q` is `bins.query(&b)`.
    pub fn offer_query(&mut self, bins: &NmsBins, b: [f32; 4], q: Query) -> bool {
        if self.is_full() || !(b[2] > b[0] && b[3] > b[1]) {
            return false;
        }
        let delta = bins.delta;
        if !bins.log_step.is_finite() {
            if self.boxes.iter().any(|k| iou_at_least(k, &b, delta)) {
                return false;
            }
            self.boxes.push(b);
            return true;
        }
        let Query { bw, bh, cx, cy } = q;
        let (mx, my) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
        // The centre cell first; a suppressing box moves to the front of its list, since the next
        // candidates (its 3D neighbours) are most likely suppressed by it again.
        const ORDER: [(i32, i32); 9] = [
            (0, 0),
            (-1, 0),
            (1, 0),
            (0, -1),
            (0, 1),
            (-1, -1),
            (1, -1),
            (-1, 1),
            (1, 1),
        ];
        for (dx, dy) in ORDER {
            let slot = self.bucket(Self::key(bw, bh, cx + dx, cy + dy));
            let mut prev = NONE;
            let mut n = self.heads[slot];
            while n != NONE {
                let Node { kept, next } = self.nodes[n as usize];
                if iou_at_least(&self.boxes[kept as usize], &b, delta) {
                    if prev != NONE {
                        self.nodes[prev as usize].next = next;
                        self.nodes[n as usize].next = self.heads[slot];
                        self.heads[slot] = n;
                    }
                    return false;
                }
                prev = n;
                n = next;
            }
        }
        let kept = self.boxes.len() as u32;
        self.boxes.push(b);
        for nbh in bh - 1..=bh + 1 {
            let sy = bins.cell_size(nbh);
            for nbw in bw - 1..=bw + 1 {
                let sx = bins.cell_size(nbw);
                let key = Self::key(nbw, nbh, ifloor(mx / sx), ifloor(my / sy));
                self.push(key, kept);
            }
        }
        true
    }
}

/// `prop3d_geometry::iou2d(a, b) >= delta` without the division (`I >= delta * U`), for the boxes NMS
/// is offered (`x2 > x1`, `y2 > y1`, where `iou2d`'s clamping of inverted boxes' areas never applies):
/// the hot path of NMS, so the same intersection and union as `iou2d` but no division.
#[inline]
fn iou_at_least(a: &[f32; 4], b: &[f32; 4], delta: f32) -> bool {
    let iw = a[2].min(b[2]) - a[0].max(b[0]);
    let ih = a[3].min(b[3]) - a[1].max(b[1]);
    if iw <= 0.0 || ih <= 0.0 {
        return false;
    }
    let i = iw * ih;
    let u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - i;
    // Same decision as `iou2d(a, b) >= delta` except within rounding of the threshold.
    i >= delta * u
}

/// Quadratic reference: indices of the kept boxes, best first.
pub fn nms_reference(boxes: &[[f32; 4]], delta: f32, k: usize) -> Vec<usize> {
    let mut kept: Vec<usize> = Vec::new();
    for (i, b) in boxes.iter().enumerate() {
        if kept.len() >= k {
            break;
        }
        if !(b[2] > b[0] && b[3] > b[1]) {
            continue;
        }
        if !kept.iter().any(|&j| iou_at_least(&boxes[j], b, delta)) {
            kept.push(i);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use prop3d_geometry::iou2d;

    fn random_boxes(seed: u64, n: usize) -> Vec<[f32; 4]> {
        let mut s = seed;
        let mut r = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f32 / (1u64 << 53) as f32
        };
        (0..n)
            .map(|_| {
                // Clustered boxes, so that suppression happens a lot.
                let cx = (r() * 8.0).floor() * 150.0 + r() * 20.0;
                let cy = 100.0 + r() * 150.0;
                let w = 20.0 + r() * 300.0;
                let h = 20.0 + r() * 150.0;
                [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0]
            })
            .collect()
    }

    #[test]
    fn nms_keeps_no_pair_above_delta_and_matches_reference() {
        for (seed, delta) in [(1u64, 0.75f32), (2, 0.75), (3, 0.5), (4, 0.9), (5, 0.3)] {
            let boxes = random_boxes(seed, 3000);
            let mut nms = Nms::new(delta, 2000, 1242, 375);
            let kept: Vec<usize> = (0..boxes.len()).filter(|&i| nms.offer(boxes[i])).collect();
            for (a, &i) in kept.iter().enumerate() {
                for &j in &kept[a + 1..] {
                    assert!(
                        iou2d(&boxes[i], &boxes[j]) < delta + 1e-6,
                        "pair above delta"
                    );
                }
            }
            assert_eq!(kept, nms_reference(&boxes, delta, 2000), "seed {seed}");
            assert!(kept.len() > 10 && kept.len() < boxes.len());
        }
    }

    #[test]
    fn nms_stops_at_capacity() {
        let boxes = random_boxes(9, 500);
        let mut nms = Nms::new(0.99, 7, 1242, 375);
        let kept = boxes.iter().filter(|b| nms.offer(**b)).count();
        assert_eq!(kept, 7);
    }

    #[test]
    fn iou_at_least_is_iou2d_at_least() {
        // Two 10x10 boxes offset by 5 in x: intersection 50, union 150.
        let a = [0.0f32, 0.0, 10.0, 10.0];
        let b = [5.0, 0.0, 15.0, 10.0];
        assert!((iou2d(&a, &b) - 1.0 / 3.0).abs() < 1e-6);
        assert!(iou_at_least(&a, &b, 0.33) && !iou_at_least(&a, &b, 0.34));
        assert!(!iou_at_least(&a, &[20.0, 20.0, 30.0, 30.0], 0.01));
        for (i, p) in random_boxes(7, 400).windows(2).enumerate() {
            for delta in [0.3f32, 0.5, 0.75, 0.9] {
                let v = iou2d(&p[0], &p[1]);
                // Same decision away from the threshold's rounding.
                if (v - delta).abs() > 1e-5 {
                    assert_eq!(iou_at_least(&p[0], &p[1], delta), v >= delta, "pair {i}");
                }
            }
        }
    }
}
