//! The plain scalar SGM: every step written the textbook way over full volumes, with u32 arithmetic and
//! explicit border tests. It allocates freely and is slow; it exists to be obviously right, and the tests
//! hold the fast [`super::Sgm`] to it bit for bit.
// Lane loops index several fixed-size arrays at once; that is what LLVM vectorises.
#![allow(clippy::needless_range_loop)]

use super::{
    COST_OUT_OF_VIEW, INVALID_DISP, Paths, SgmConfig, census_offsets, lr_check_row, p2_lut, post,
    subpixel,
};
use crate::DepthError;

/// Census 9x7 with replicated borders.
pub fn census(img: &[u8], w: usize, h: usize) -> Vec<u64> {
    let mut out = vec![0u64; w * h];
    let at = |x: isize, y: isize| {
        let xc = x.clamp(0, w as isize - 1) as usize;
        let yc = y.clamp(0, h as isize - 1) as usize;
        img[yc * w + xc]
    };
    for y in 0..h {
        for x in 0..w {
            let c = img[y * w + x];
            let mut bits = 0u64;
            for (dx, dy) in census_offsets() {
                bits = (bits << 1) | u64::from(at(x as isize + dx, y as isize + dy) < c);
            }
            out[y * w + x] = bits;
        }
    }
    out
}

/// Full cost volume `C[(y * w + x) * nd + d]`.
pub fn cost_volume(cl: &[u64], cr: &[u64], w: usize, h: usize, nd: usize) -> Vec<u8> {
    let mut c = vec![0u8; w * h * nd];
    for y in 0..h {
        for x in 0..w {
            for d in 0..nd {
                c[(y * w + x) * nd + d] = if d <= x {
                    (cl[y * w + x] ^ cr[y * w + x - d]).count_ones() as u8
                } else {
                    COST_OUT_OF_VIEW
                };
            }
        }
    }
    c
}

/// Aggregated cost `S = sum_r L_r` over the configured directions.
pub fn aggregate(img: &[u8], cost: &[u8], w: usize, h: usize, cfg: &SgmConfig) -> Vec<u32> {
    let nd = cfg.num_disparities;
    let lut = p2_lut(cfg);
    let p1 = u32::from(cfg.p1);
    let mut dirs: Vec<(isize, isize)> = vec![(1, 0), (-1, 0), (0, 1), (0, -1)];
    if cfg.paths == Paths::Eight {
        dirs.extend([(1, 1), (-1, 1), (1, -1), (-1, -1)]);
    }
    let mut sum = vec![0u32; w * h * nd];
    let mut lr = vec![0u32; w * h * nd];
    for &(dx, dy) in &dirs {
        let (ys, xs) = (path_order(h, dy), path_order(w, dx));
        for &y in &ys {
            for &x in &xs {
                let p = y * w + x;
                let (px, py) = (x as isize - dx, y as isize - dy);
                let inside = px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h;
                if !inside {
                    for d in 0..nd {
                        lr[p * nd + d] = u32::from(cost[p * nd + d]);
                    }
                    continue;
                }
                let q = py as usize * w + px as usize;
                let di = (i32::from(img[p]) - i32::from(img[q])).unsigned_abs() as usize;
                let p2 = u32::from(lut[di]);
                let prev: Vec<u32> = lr[q * nd..(q + 1) * nd].to_vec();
                let min_prev = prev.iter().copied().min().unwrap_or(0);
                for d in 0..nd {
                    let mut m = prev[d];
                    if d > 0 {
                        m = m.min(prev[d - 1] + p1);
                    }
                    if d + 1 < nd {
                        m = m.min(prev[d + 1] + p1);
                    }
                    m = m.min(min_prev + p2);
                    lr[p * nd + d] = u32::from(cost[p * nd + d]) + m - min_prev;
                }
            }
        }
        for (s, l) in sum.iter_mut().zip(&lr) {
            *s += *l;
        }
    }
    sum
}

/// The order in which a path in direction `step` (along one axis) visits `0..n`.
pub(crate) fn path_order(n: usize, step: isize) -> Vec<usize> {
    if step >= 0 {
        (0..n).collect()
    } else {
        (0..n).rev().collect()
    }
}

/// Winner-take-all, uniqueness, sub-pixel and left-right check: the raw disparity map.
pub fn select(sum: &[u32], w: usize, h: usize, cfg: &SgmConfig) -> Vec<f32> {
    let nd = cfg.num_disparities;
    let mut disp = vec![INVALID_DISP; w * h];
    let mut best = vec![-1i32; w];
    let mut bcost = vec![u32::MAX; w];
    let mut claim_d = vec![0i32; w];
    let mut claim_c = vec![0u32; w];
    for y in 0..h {
        for x in 0..w {
            let s = &sum[(y * w + x) * nd..(y * w + x + 1) * nd];
            let mut bd = 0usize;
            for d in 1..nd {
                if s[d] < s[bd] {
                    bd = d;
                }
            }
            let min = s[bd];
            let u = u64::from(cfg.uniqueness);
            let unique = (0..nd).all(|d| {
                d.abs_diff(bd) <= 1 || u64::from(s[d]) * (100 - u) >= u64::from(min) * 100
            });
            if !unique {
                best[x] = -1;
                bcost[x] = u32::MAX;
                disp[y * w + x] = INVALID_DISP;
                continue;
            }
            best[x] = bd as i32;
            bcost[x] = min;
            disp[y * w + x] = if bd > 0 && bd + 1 < nd {
                subpixel(bd, s[bd - 1], min, s[bd + 1])
            } else {
                bd as f32
            };
        }
        lr_check_row(
            &best,
            &bcost,
            &mut disp[y * w..(y + 1) * w],
            &mut claim_d,
            &mut claim_c,
            cfg.lr_max_diff,
        );
    }
    disp
}

/// The whole reference pipeline, post-processing included.
pub fn sgm(
    left: &[u8],
    right: &[u8],
    w: usize,
    h: usize,
    cfg: &SgmConfig,
) -> Result<Vec<f32>, DepthError> {
    cfg.validate()?;
    super::check_len("left image", left.len(), w, h)?;
    super::check_len("right image", right.len(), w, h)?;
    let cl = census(left, w, h);
    let cr = census(right, w, h);
    let cost = cost_volume(&cl, &cr, w, h, cfg.num_disparities);
    let sum = aggregate(left, &cost, w, h, cfg);
    let mut disp = select(&sum, w, h, cfg);
    let mut post = post::PostProcessor::new(w, h);
    post.run(&mut disp, cfg);
    Ok(disp)
}
