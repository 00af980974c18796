//! SGM on a full KITTI pair (object training 000107, 1242x375, 128 disparities).
//!
//! `cargo bench -p prop3d-depth --bench sgm` (set `RAYON_NUM_THREADS=1` for one core).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use prop3d_depth::cli::read_gray;
use prop3d_depth::sgm::{Paths, Search, Sgm, SgmConfig, SimdChoice};

fn bench(c: &mut Criterion) {
    let Some(root) = prop3d_kitti::kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return;
    };
    let dir = root.join("object/training");
    let (l, w, h) = read_gray(&dir.join("image_2/000107.png")).expect("read png");
    let (r, _, _) = read_gray(&dir.join("image_3/000107.png")).expect("read png");
    let mut g = c.benchmark_group("sgm_1242x375_d128");
    g.throughput(Throughput::Elements((w * h) as u64));
    g.sample_size(30);
    let (ctf, all) = (Search::CoarseToFine, Search::Full);
    let variants = [
        ("ctf_auto_full", ctf, Paths::Four, SimdChoice::Auto, true),
        (
            "ctf_portable_full",
            ctf,
            Paths::Four,
            SimdChoice::Portable,
            true,
        ),
        ("4paths_auto_full", all, Paths::Four, SimdChoice::Auto, true),
        ("4paths_auto_raw", all, Paths::Four, SimdChoice::Auto, false),
        ("4paths_avx2_full", all, Paths::Four, SimdChoice::Avx2, true),
        (
            "4paths_portable_full",
            all,
            Paths::Four,
            SimdChoice::Portable,
            true,
        ),
        (
            "8paths_auto_full",
            all,
            Paths::Eight,
            SimdChoice::Auto,
            true,
        ),
    ];
    for (name, search, paths, simd, full) in variants {
        let cfg = SgmConfig {
            search,
            paths,
            simd,
            ..SgmConfig::default()
        };
        let mut sgm = Sgm::new(w, h, cfg).expect("config");
        let mut out = vec![0f32; w * h];
        g.bench_function(name, |b| {
            b.iter(|| {
                if full {
                    sgm.compute(&l, &r, &mut out).expect("sgm");
                } else {
                    sgm.compute_raw(&l, &r, &mut out).expect("sgm");
                }
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
