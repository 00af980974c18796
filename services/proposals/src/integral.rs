//! 3D integral accumulators ("integral images in 3D", paper Sec. 3.2 "Discretization and Accumulators").
//!
//! A volume of `nx x nl x nz` voxel values `v[x][l][z]` is turned into the accumulator
//! `I[x][l][z] = sum_{x' < x, l' < l, z' < z} v[x'][l'][z']` of size `(nx+1) x (nl+1) x (nz+1)`, so that any
//! axis-aligned box sum costs 8 lookups. Values and sums are `u32` with *wrapping* arithmetic: the
//! inclusion-exclusion of a box sum is exact modulo 2^32, so a box sum is exact whenever the true box sum
//! fits in a `u32`, whatever the total of the volume (a fixed-point height prior scaled by 4096 over a
//! 3.4 M voxel grid overflows as a total, never as a box sum).
//!
//! Layout: `[x][l][z]`, `z` contiguous, so that a sweep of box positions along `z` reads 8 contiguous rows
//! (see [`crate::sweep`]). [`IntegralVolume::build_reference`] is the plain scalar oracle;
//! [`build_slab_prefix`] and [`add_plane`] are the pieces of the fast, parallel build used by
//! [`crate::grid::VoxelGrids`].

/// One 3D integral accumulator over a `nx x nl x nz` voxel grid.
#[derive(Debug, Clone)]
pub struct IntegralVolume {
    nx: usize,
    nl: usize,
    nz: usize,
    data: Vec<u32>,
}

impl IntegralVolume {
    /// A zeroed accumulator for a `nx x nl x nz` grid.
    pub fn new(nx: usize, nl: usize, nz: usize) -> Self {
        Self {
            nx,
            nl,
            nz,
            data: vec![0; (nx + 1) * (nl + 1) * (nz + 1)],
        }
    }

    /// Voxel dimensions `(nx, nl, nz)`.
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.nx, self.nl, self.nz)
    }

    /// The raw accumulator, `[x][l][z]` with strides `((nl+1)*(nz+1), nz+1, 1)`.
    pub fn data(&self) -> &[u32] {
        &self.data
    }

    /// Mutable raw accumulator (same layout as [`Self::data`]).
    pub fn data_mut(&mut self) -> &mut [u32] {
        &mut self.data
    }

    /// Accumulator value `I[x][l][z]` (indices into the `(nx+1) x (nl+1) x (nz+1)` array).
    #[inline]
    pub fn at(&self, x: usize, l: usize, z: usize) -> u32 {
        self.data[(x * (self.nl + 1) + l) * (self.nz + 1) + z]
    }

    /// Sum of the voxel values over the half-open box `[x0, x1) x [l0, l1) x [z0, z1)`. Ranges must satisfy
    /// `x0 <= x1 <= nx` etc. (checked in debug builds; indices beyond the grid panic).
    #[inline]
    pub fn box_sum(&self, x0: usize, x1: usize, l0: usize, l1: usize, z0: usize, z1: usize) -> u32 {
        debug_assert!(x0 <= x1 && x1 <= self.nx);
        debug_assert!(l0 <= l1 && l1 <= self.nl);
        debug_assert!(z0 <= z1 && z1 <= self.nz);
        let far = self
            .at(x1, l1, z1)
            .wrapping_sub(self.at(x0, l1, z1))
            .wrapping_sub(self.at(x1, l0, z1))
            .wrapping_add(self.at(x0, l0, z1));
        let near = self
            .at(x1, l1, z0)
            .wrapping_sub(self.at(x0, l1, z0))
            .wrapping_sub(self.at(x1, l0, z0))
            .wrapping_add(self.at(x0, l0, z0));
        far.wrapping_sub(near)
    }

    /// Scalar reference build from dense voxel values `values[(x*nl + l)*nz + z]`, by the textbook
    /// 7-term inclusion-exclusion recurrence. The oracle for the fast build.
    ///
    /// # Panics
    /// If `values.len() != nx*nl*nz` (a programming error).
    pub fn build_reference(&mut self, values: &[u32]) {
        assert_eq!(values.len(), self.nx * self.nl * self.nz, "value grid size");
        let (nl1, nz1) = (self.nl + 1, self.nz + 1);
        let idx = |x: usize, l: usize, z: usize| (x * nl1 + l) * nz1 + z;
        self.data.iter_mut().for_each(|v| *v = 0);
        for x in 1..=self.nx {
            for l in 1..=self.nl {
                for z in 1..=self.nz {
                    let v = values[((x - 1) * self.nl + (l - 1)) * self.nz + (z - 1)];
                    let s = v
                        .wrapping_add(self.data[idx(x - 1, l, z)])
                        .wrapping_add(self.data[idx(x, l - 1, z)])
                        .wrapping_add(self.data[idx(x, l, z - 1)])
                        .wrapping_sub(self.data[idx(x - 1, l - 1, z)])
                        .wrapping_sub(self.data[idx(x - 1, l, z - 1)])
                        .wrapping_sub(self.data[idx(x, l - 1, z - 1)])
                        .wrapping_add(self.data[idx(x - 1, l - 1, z - 1)]);
                    self.data[idx(x, l, z)] = s;
                }
            }
        }
    }

    /// Fast build from dense values: per-slab 2D prefix sums in parallel, then the prefix along `x` in
    /// parallel blocks (see [`build_slab_prefix`], [`add_plane`]). Same result as
    /// [`Self::build_reference`]. Used by tests and benches; the per-frame path fuses the value
    /// computation into the slab pass instead of materialising `values`.
    ///
    /// # Panics
    /// If `values.len() != nx*nl*nz` (a programming error).
    pub fn build_parallel(&mut self, values: &[u32]) {
        use rayon::prelude::*;
        assert_eq!(values.len(), self.nx * self.nl * self.nz, "value grid size");
        let (nl, nz) = (self.nl, self.nz);
        let plane = (nl + 1) * (nz + 1);
        let (first, rest) = self.data.split_at_mut(plane);
        first.iter_mut().for_each(|v| *v = 0);
        rest.par_chunks_mut(plane)
            .zip(values.par_chunks(nl * nz))
            .for_each(|(slab, vals)| {
                for (l, row) in vals.chunks(nz).enumerate() {
                    let dst = &mut slab[(l + 1) * (nz + 1)..(l + 2) * (nz + 1)];
                    dst[0] = 0;
                    dst[1..].copy_from_slice(row);
                }
                build_slab_prefix(slab, nl, nz);
            });
        prefix_along_x(&mut self.data, plane, 8);
    }
}

/// In-place 2D prefix sum of one `(nl+1) x (nz+1)` slab whose rows `1..=nl`, columns `1..=nz` hold voxel
/// values; row 0 and column 0 are set to 0. Inlined into its callers' instruction-set builds.
#[inline(always)]
pub fn build_slab_prefix(slab: &mut [u32], nl: usize, nz: usize) {
    let w = nz + 1;
    slab[..w].iter_mut().for_each(|v| *v = 0);
    // Prefix along z of every row, four rows at a time: four independent add chains instead of one
    // (a row's chain is serial; the rows' are not).
    let rows = &mut slab[w..(nl + 1) * w];
    let mut quads = rows.chunks_exact_mut(4 * w);
    for q in &mut quads {
        let (r0, rest) = q.split_at_mut(w);
        let (r1, rest) = rest.split_at_mut(w);
        let (r2, r3) = rest.split_at_mut(w);
        let (mut a, mut b, mut c, mut d) = (0u32, 0u32, 0u32, 0u32);
        for (((x0, x1), x2), x3) in r0[1..]
            .iter_mut()
            .zip(r1[1..].iter_mut())
            .zip(r2[1..].iter_mut())
            .zip(r3[1..].iter_mut())
        {
            a = a.wrapping_add(*x0);
            b = b.wrapping_add(*x1);
            c = c.wrapping_add(*x2);
            d = d.wrapping_add(*x3);
            (*x0, *x1, *x2, *x3) = (a, b, c, d);
        }
        (r0[0], r1[0], r2[0], r3[0]) = (0, 0, 0, 0);
    }
    for row in quads.into_remainder().chunks_exact_mut(w) {
        row[0] = 0;
        let mut run = 0u32;
        for v in row[1..].iter_mut() {
            run = run.wrapping_add(*v);
            *v = run;
        }
    }
    // Then along l: each row plus the (finished) row above it.
    for l in 2..=nl {
        let (above, row) = slab[(l - 1) * w..(l + 1) * w].split_at_mut(w);
        for (v, a) in row.iter_mut().zip(above.iter()) {
            *v = v.wrapping_add(*a);
        }
    }
}

/// `dst[i] += src[i]` (wrapping), the step of the prefix sum along `x`. Auto-vectorised.
#[inline(always)]
pub fn add_plane(dst: &mut [u32], src: &[u32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = d.wrapping_add(*s);
    }
}

/// Prefix sum along the slowest axis of `data` (a sequence of `plane`-long slabs whose slab-local prefix
/// sums are already done), in `blocks` parallel blocks: each block accumulates locally, then every block
/// but the first adds the running total of the blocks before it (a two-pass parallel scan). Uses a small
/// stack of carry planes allocated here; the per-frame path uses [`prefix_along_x_with`] instead.
pub fn prefix_along_x(data: &mut [u32], plane: usize, blocks: usize) {
    let mut carry = vec![0u32; plane * blocks.max(1)];
    prefix_along_x_with(data, plane, blocks, &mut carry);
}

/// [`prefix_along_x`] with caller-provided carry storage (`blocks * plane` values), allocation-free.
pub fn prefix_along_x_with(data: &mut [u32], plane: usize, blocks: usize, carry: &mut [u32]) {
    use rayon::prelude::*;
    let nslabs = data.len() / plane;
    if nslabs == 0 {
        return;
    }
    let per = nslabs.div_ceil(blocks.clamp(1, nslabs));
    // Pass 1: local scans.
    data.par_chunks_mut(per * plane).for_each(|block| {
        let mut chunks = block.chunks_mut(plane);
        if let Some(mut prev) = chunks.next() {
            for cur in chunks {
                add_plane(cur, prev);
                prev = cur;
            }
        }
    });
    add_block_carries(data, plane, per, carry);
}

/// Second half of the blocked parallel scan along the slowest axis: `data` is split in blocks of `per`
/// slabs, each already scanned locally; this adds to every block the total of the blocks before it.
/// `carry` needs `plane * number_of_blocks` values.
pub fn add_block_carries(data: &mut [u32], plane: usize, per: usize, carry: &mut [u32]) {
    use rayon::prelude::*;
    let nslabs = data.len() / plane;
    let nblocks = nslabs.div_ceil(per.max(1));
    if nblocks <= 1 {
        return;
    }
    let carry = &mut carry[..plane * nblocks];
    // carry[b] = sum of the last slabs of blocks 0..b (block 0's carry is unused).
    carry[..plane].iter_mut().for_each(|v| *v = 0);
    for b in 1..nblocks {
        let last = (b * per - 1) * plane;
        let (done, next) = carry.split_at_mut(b * plane);
        let next = &mut next[..plane];
        next.copy_from_slice(&done[(b - 1) * plane..]);
        add_plane(next, &data[last..last + plane]);
    }
    data.par_chunks_mut(per * plane)
        .zip(carry.par_chunks(plane))
        .skip(1)
        .for_each(|(block, c)| {
            for slab in block.chunks_mut(plane) {
                add_plane(slab, c);
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small xorshift generator, so tests are deterministic without extra dependencies.
    pub(crate) struct Rng(pub u64);
    impl Rng {
        pub fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        pub fn below(&mut self, n: usize) -> usize {
            (self.next() % n as u64) as usize
        }
    }

    fn brute(values: &[u32], dims: (usize, usize, usize), b: [usize; 6]) -> u64 {
        let (_, nl, nz) = dims;
        let mut s = 0u64;
        for x in b[0]..b[1] {
            for l in b[2]..b[3] {
                for z in b[4]..b[5] {
                    s += values[(x * nl + l) * nz + z] as u64;
                }
            }
        }
        s
    }

    fn random_range(rng: &mut Rng, n: usize) -> (usize, usize) {
        let a = rng.below(n + 1);
        let b = rng.below(n + 1);
        (a.min(b), a.max(b))
    }

    #[test]
    fn box_sums_equal_brute_force_on_random_grids() {
        let mut rng = Rng(0x9e3779b97f4a7c15);
        for trial in 0..20 {
            let dims = (1 + rng.below(17), 1 + rng.below(9), 1 + rng.below(23));
            let n = dims.0 * dims.1 * dims.2;
            // Mix binary grids (occupancy) and large fixed-point values (height prior).
            let values: Vec<u32> = (0..n)
                .map(|_| {
                    if trial % 2 == 0 {
                        (rng.next() & 1) as u32
                    } else {
                        (rng.next() % 4097) as u32
                    }
                })
                .collect();
            let mut reference = IntegralVolume::new(dims.0, dims.1, dims.2);
            reference.build_reference(&values);
            let mut fast = IntegralVolume::new(dims.0, dims.1, dims.2);
            fast.build_parallel(&values);
            assert_eq!(
                reference.data(),
                fast.data(),
                "fast build differs, dims {dims:?}"
            );
            for _ in 0..200 {
                let (x0, x1) = random_range(&mut rng, dims.0);
                let (l0, l1) = random_range(&mut rng, dims.1);
                let (z0, z1) = random_range(&mut rng, dims.2);
                let want = brute(&values, dims, [x0, x1, l0, l1, z0, z1]);
                assert_eq!(fast.box_sum(x0, x1, l0, l1, z0, z1) as u64, want);
            }
        }
    }

    #[test]
    fn wrapping_totals_still_give_exact_box_sums() {
        // Total far beyond u32::MAX, every box sum below it.
        let dims = (40, 6, 50);
        let values = vec![2_000_000u32; dims.0 * dims.1 * dims.2];
        let mut v = IntegralVolume::new(dims.0, dims.1, dims.2);
        v.build_parallel(&values);
        assert_eq!(v.box_sum(3, 5, 1, 3, 10, 12), 2_000_000 * 8);
        assert_eq!(v.box_sum(39, 40, 5, 6, 49, 50), 2_000_000);
    }

    #[test]
    fn parallel_prefix_handles_any_block_count() {
        let mut rng = Rng(7);
        let plane = 13;
        for nslabs in [1usize, 2, 3, 7, 16, 33] {
            let data: Vec<u32> = (0..plane * nslabs).map(|_| rng.below(100) as u32).collect();
            let mut want = data.clone();
            for s in 1..nslabs {
                for i in 0..plane {
                    want[s * plane + i] += want[(s - 1) * plane + i];
                }
            }
            for blocks in [1usize, 2, 3, 8, 64] {
                let mut got = data.clone();
                prefix_along_x(&mut got, plane, blocks);
                assert_eq!(got, want, "nslabs {nslabs} blocks {blocks}");
            }
        }
    }
}
