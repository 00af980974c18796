//! Greedy non-maximum suppression on the proposals' 2D boxes (paper Sec. 3.2: "we perform NMS in 2D as it
//! achieves similar recall as NMS in 3D while being much faster"; delta = 0.75).
//!
//! Candidates arrive best first; a candidate is kept iff its 2D IoU with every kept box is below `delta`.
//! Kept boxes are bucketed by centre in a uniform grid of [`CELL_PX`] cells. For `delta > 1/2`, two boxes
//! with IoU >= delta have centres closer than `(1 - delta) * w` in x and `(1 - delta) * h` in y for the
//! width/height of *either* box (the intersection is at least `delta` times either area, so its width is
//! at least `delta * max(w1, w2)`, and it is at most `(w1 + w2)/2 - |dx|`), so a query only visits the
//! cells within that radius of the candidate's centre. For `delta <= 1/2` the query visits every cell.
//! [`nms_reference`] is the quadratic oracle.

/// Bucket size of the kept-box grid (px).
pub const CELL_PX: f32 = 32.0;
const NONE: u32 = u32::MAX;

/// 2D IoU of `[x1, y1, x2, y2]` boxes (continuous areas).
#[inline]
pub fn iou2d(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let iw = a[2].min(b[2]) - a[0].max(b[0]);
    let ih = a[3].min(b[3]) - a[1].max(b[1]);
    if iw <= 0.0 || ih <= 0.0 {
        return 0.0;
    }
    let i = iw * ih;
    let u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - i;
    if u <= 0.0 { 0.0 } else { i / u }
}

/// Greedy NMS state for up to `capacity` kept boxes over a `width x height` image. Allocated once.
///
/// Buckets are 4D: centre cell (x, y) and log-width / log-height bins of `ln(1/delta)`, since
/// IoU >= delta also needs `delta <= w2/w1 <= 1/delta` (and the same for heights), so a query visits
/// the neighbouring size bins only.
#[derive(Debug)]
pub struct Nms {
    delta: f32,
    capacity: usize,
    cw: usize,
    ch: usize,
    nsw: usize,
    nsh: usize,
    log_step: f32,
    head: Vec<u32>,
    next: Vec<u32>,
    cell_of: Vec<u32>,
    boxes: Vec<[f32; 4]>,
}

impl Nms {
    pub fn new(delta: f32, capacity: usize, width: u32, height: u32) -> Self {
        let cw = ((width as f32 / CELL_PX).ceil() as usize).max(1);
        let ch = ((height as f32 / CELL_PX).ceil() as usize).max(1);
        // Size bucketing needs delta > 1/2 (then matching sizes are at most one bin apart).
        let log_step = if delta > 0.5 { (1.0 / delta).ln() } else { f32::INFINITY };
        let bins = |side: u32| {
            if log_step.is_finite() {
                ((side.max(2) as f32).ln() / log_step) as usize + 2
            } else {
                1
            }
        };
        let (nsw, nsh) = (bins(width), bins(height));
        Self {
            delta,
            capacity,
            cw,
            ch,
            nsw,
            nsh,
            log_step,
            head: vec![NONE; cw * ch * nsw * nsh],
            next: Vec::with_capacity(capacity),
            cell_of: Vec::with_capacity(capacity),
            boxes: Vec::with_capacity(capacity),
        }
    }

    /// Forgets every kept box.
    pub fn clear(&mut self) {
        for &c in &self.cell_of {
            self.head[c as usize] = NONE;
        }
        self.next.clear();
        self.cell_of.clear();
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
    fn cell(&self, x: f32, y: f32) -> (usize, usize) {
        let cx = ((x / CELL_PX).max(0.0) as usize).min(self.cw - 1);
        let cy = ((y / CELL_PX).max(0.0) as usize).min(self.ch - 1);
        (cx, cy)
    }

    #[inline]
    fn size_bin(&self, side: f32, n: usize) -> usize {
        if self.log_step.is_finite() {
            ((side.max(1.0).ln() / self.log_step) as usize).min(n - 1)
        } else {
            0
        }
    }

    #[inline]
    fn index(&self, cx: usize, cy: usize, sw: usize, sh: usize) -> usize {
        ((sh * self.nsw + sw) * self.ch + cy) * self.cw + cx
    }

    /// Offers the next-best box; returns whether it was kept.
    pub fn offer(&mut self, b: [f32; 4]) -> bool {
        if self.is_full() || !(b[2] > b[0] && b[3] > b[1]) {
            return false;
        }
        let (w, h) = (b[2] - b[0], b[3] - b[1]);
        let (mx, my) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
        let (c0, c1) = if self.delta > 0.5 {
            let rx = (1.0 - self.delta) * w;
            let ry = (1.0 - self.delta) * h;
            (self.cell(mx - rx, my - ry), self.cell(mx + rx, my + ry))
        } else {
            ((0, 0), (self.cw - 1, self.ch - 1))
        };
        let (bw, bh) = (self.size_bin(w, self.nsw), self.size_bin(h, self.nsh));
        for sh in bh.saturating_sub(1)..=(bh + 1).min(self.nsh - 1) {
            for sw in bw.saturating_sub(1)..=(bw + 1).min(self.nsw - 1) {
                for cy in c0.1..=c1.1 {
                    for cx in c0.0..=c1.0 {
                        let mut k = self.head[self.index(cx, cy, sw, sh)];
                        while k != NONE {
                            if iou2d(&self.boxes[k as usize], &b) >= self.delta {
                                return false;
                            }
                            k = self.next[k as usize];
                        }
                    }
                }
            }
        }
        let (cx, cy) = self.cell(mx, my);
        let cell = self.index(cx, cy, bw, bh);
        let id = self.boxes.len() as u32;
        self.boxes.push(b);
        self.next.push(self.head[cell]);
        self.cell_of.push(cell as u32);
        self.head[cell] = id;
        true
    }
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
        if kept.iter().all(|&j| iou2d(&boxes[j], b) < delta) {
            kept.push(i);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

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
                    assert!(iou2d(&boxes[i], &boxes[j]) < delta, "pair above delta");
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
    fn iou2d_hand_example() {
        // Two 10x10 boxes offset by 5 in x: intersection 50, union 150.
        let a = [0.0, 0.0, 10.0, 10.0];
        let b = [5.0, 0.0, 15.0, 10.0];
        assert!((iou2d(&a, &b) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(iou2d(&a, &[20.0, 20.0, 30.0, 30.0]), 0.0);
    }
}
