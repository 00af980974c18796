//! Unit tests of the grids, the sweep and the stage on synthetic scenes built in the test.

use prop3d_frames::Proposal;
use prop3d_geometry::{Box3d, box3d_iou};

use crate::grid::{Camera, GridSpec, HeightPrior, RoadPlane, VoxelGrids};
use crate::model::{Group, ProposalModel, Template};
use crate::stage::{ProposalStage, StageConfig};
use crate::sweep;

/// KITTI 000000's P2.
pub(crate) const P2: [f64; 12] = [
    7.070493e2,
    0.0,
    6.040814e2,
    4.575831e1,
    0.0,
    7.070493e2,
    1.805066e2,
    -3.454157e-1,
    0.0,
    0.0,
    1.0,
    4.981016e-3,
];

pub(crate) fn camera() -> Camera {
    Camera::new(&P2, 1242, 375).expect("valid camera")
}

pub(crate) struct Rng(pub u64);
impl Rng {
    pub fn f(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A tilted road plane (about 1 degree of pitch and a little roll), camera 1.65 m above it.
pub(crate) const PLANE: [f32; 4] = [-0.007, -0.9998, -0.0198, 1.68];

/// Road points on a 0.25 m lattice plus the visible surfaces (camera-facing side, front, top) of a
/// box, sampled every 0.05 m.
pub(crate) fn scene(b: &Box3d, rng: &mut Rng) -> Vec<[f32; 4]> {
    let plane = RoadPlane::new(PLANE).expect("plane");
    let mut pts = Vec::new();
    let mut z = 3.0f32;
    while z < 40.0 {
        let mut x = -12.0f32;
        while x < 12.0 {
            let (jx, jz) = (rng.f() * 0.1, rng.f() * 0.1);
            let y = plane.y_at(x + jx, z + jz) + (rng.f() - 0.5) * 0.04;
            pts.push([x + jx, y, z + jz, 0.0]);
            x += 0.25;
        }
        z += 0.25;
    }
    // Axis-aligned box (yaw 0): length along x.
    let [bx, by, bz] = b.location.map(|v| v as f32);
    let (hx, hz, h) = (b.l as f32 / 2.0, b.w as f32 / 2.0, b.h as f32);
    let step = 0.05;
    let n = |len: f32| (len / step) as usize;
    for i in 0..=n(2.0 * hx) {
        for j in 0..=n(h) {
            // Front face (z = bz - hz).
            pts.push([
                bx - hx + i as f32 * step,
                by - j as f32 * step,
                bz - hz,
                0.0,
            ]);
        }
        for j in 0..=n(2.0 * hz) {
            // Top face.
            pts.push([
                bx - hx + i as f32 * step,
                by - h,
                bz - hz + j as f32 * step,
                0.0,
            ]);
        }
    }
    let side = if bx > 0.0 { bx - hx } else { bx + hx };
    for i in 0..=n(2.0 * hz) {
        for j in 0..=n(h) {
            pts.push([side, by - j as f32 * step, bz - hz + i as f32 * step, 0.0]);
        }
    }
    pts
}

fn small_spec() -> GridSpec {
    GridSpec {
        x_min: -6.0,
        x_max: 6.0,
        z_min: 2.0,
        z_max: 22.0,
        layers: 18,
        ..GridSpec::default()
    }
}

#[test]
fn fused_grid_build_matches_scalar_reference() {
    let mut rng = Rng(0xdead_beef_1234_5678);
    let gt = Box3d::new([1.5, 1.6, 12.0], 1.5, 1.6, 3.9, 0.0);
    let pts = scene(&gt, &mut rng);
    let priors = [
        HeightPrior {
            mean_m: 1.5,
            sigma_m: 0.3,
        },
        HeightPrior {
            mean_m: 0.9,
            sigma_m: 0.5,
        },
    ];
    let mut grids = VoxelGrids::new(small_spec(), &priors, 1242, 375).expect("grids");
    let plane = RoadPlane::new(PLANE).expect("plane");
    let stats = grids.build(&pts, plane, camera()).expect("build");
    assert!(stats.occupied_voxels > 500, "{stats:?}");
    let d = grids.dims();
    // Every voxel's value from single-voxel box sums equals the scalar reference.
    let mut n_free = 0;
    let mut n_occ = 0;
    for x in 0..d.nx {
        for l in 0..d.nl {
            for z in (0..d.nz).step_by(3) {
                let want = grids.reference_values(x, l, z).expect("built");
                let (p, nf) = grids.occ_nf_sums(x, x + 1, l, l + 1, z, z + 1);
                let mut got = vec![p, nf];
                got.extend(
                    (crate::grid::VOL_HEIGHT..grids.volumes())
                        .map(|v| grids.box_sum(v, x, x + 1, l, l + 1, z, z + 1)),
                );
                assert_eq!(got, want, "voxel {x} {l} {z}");
                n_occ += want[0] as usize;
                n_free += (want[1] == 0) as usize;
            }
        }
    }
    assert!(n_occ > 100 && n_free > 1000, "occ {n_occ} free {n_free}");
    // Re-building with other points leaves no trace of the previous frame.
    grids.build(&pts[..10], plane, camera()).expect("rebuild");
    assert_eq!(
        grids.occupied_list().len(),
        10.min(grids.occupied_list().len())
    );
    let (total, _) = grids.occ_nf_sums(0, d.nx, 0, d.nl, 0, d.nz);
    assert_eq!(total as usize, grids.occupied_list().len());
}

#[test]
fn free_space_behind_a_wall_is_not_free_and_in_front_is() {
    // A wall of points across the road at z = 10 m.
    let plane = RoadPlane::new([0.0, -1.0, 0.0, 1.65]).expect("plane");
    let mut pts = Vec::new();
    for i in 0..400 {
        for j in 0..60 {
            pts.push([-5.0 + i as f32 * 0.025, 1.6 - j as f32 * 0.05, 10.05, 0.0]);
        }
    }
    let mut g = VoxelGrids::new(small_spec(), &[], 1242, 375).expect("grids");
    g.build(&pts, plane, camera()).expect("build");
    // Voxel at x = 0, height ~1 m, z = 6 m (in front): free. z = 15 m (behind): not free.
    let ix = 30; // x in [0, 0.2)
    let l = g.spec().below_road_layers + 5;
    let iz_front = ((6.0 - 2.0) / 0.2) as usize;
    let iz_back = ((15.0 - 2.0) / 0.2) as usize;
    assert_eq!(
        g.occ_nf_sums(ix, ix + 1, l, l + 1, iz_front, iz_front + 1),
        (0, 0)
    );
    assert_eq!(
        g.occ_nf_sums(ix, ix + 1, l, l + 1, iz_back, iz_back + 1),
        (0, 1)
    );
    // The wall itself: occupied, not free.
    let iz_wall = ((10.05 - 2.0) / 0.2) as usize;
    assert_eq!(
        g.occ_nf_sums(ix, ix + 1, l, l + 1, iz_wall, iz_wall + 1),
        (1, 1)
    );
}

#[test]
fn sweep_matches_scalar_features_on_random_scene() {
    let mut rng = Rng(42);
    let gt = Box3d::new([-2.0, 1.6, 9.0], 1.5, 1.6, 3.9, 0.0);
    let mut pts = scene(&gt, &mut rng);
    // Add clutter.
    for _ in 0..3000 {
        pts.push([
            rng.f() * 12.0 - 6.0,
            rng.f() * 3.0 - 1.0,
            2.0 + rng.f() * 20.0,
            0.0,
        ]);
    }
    let prior = [HeightPrior {
        mean_m: 1.5,
        sigma_m: 0.3,
    }];
    let mut g = VoxelGrids::new(small_spec(), &prior, 1242, 375).expect("grids");
    g.build(&pts, RoadPlane::new(PLANE).expect("plane"), camera())
        .expect("build");
    let w = [-1.0, -0.5, -2.0, -0.3];
    let grow = sweep::grow_voxels(0.2);
    for t in [[1.5f32, 1.6, 3.9], [0.6, 0.6, 0.6], [1.8, 0.7, 1.8]] {
        let tpl = Template {
            class: 0,
            size: t,
            cluster_size: 1,
        };
        for orient in 0..2 {
            for plane in 0..3 {
                let Some(sh) = sweep::box_shape(&g, &tpl, orient, plane, 1) else {
                    continue;
                };
                for ix in 0..g.dims().nx {
                    let job = sweep::RowJob {
                        grids: &g,
                        prior: 0,
                        shape: sh,
                        ix,
                        grow,
                        weights: w,
                        first_iz: if plane == 0 {
                            0
                        } else {
                            sweep::far_start(&g, &sh, ix)
                        },
                    };
                    let mut row = vec![0f32; g.dims().nz];
                    sweep::sweep_row(&job, &mut row);
                    for (iz, &e) in row.iter().enumerate() {
                        let outside = iz + sh.lz > g.dims().nz || ix + sh.lx > g.dims().nx;
                        let want = if outside || iz < job.first_iz {
                            None
                        } else {
                            sweep::features(&g, 0, &sh, ix, iz, grow)
                                .map(|phi| sweep::energy(&w, &phi))
                        };
                        match want {
                            None => assert_eq!(e, f32::INFINITY, "ix {ix} iz {iz}"),
                            Some(v) => assert!(
                                (e - v).abs() <= 1e-4 * (1.0 + v.abs()),
                                "ix {ix} iz {iz}: sweep {e} reference {v}"
                            ),
                        }
                    }
                }
            }
        }
    }
}

fn car_model(weights: [f32; 4]) -> ProposalModel {
    ProposalModel {
        groups: vec![Group {
            name: "Car".into(),
            templates: vec![
                Template {
                    class: 0,
                    size: [1.5, 1.6, 3.9],
                    cluster_size: 1,
                },
                Template {
                    class: 0,
                    size: [1.5, 1.7, 4.5],
                    cluster_size: 1,
                },
            ],
            prior: HeightPrior {
                mean_m: 1.5,
                sigma_m: 0.25,
            },
            weights,
        }],
        sigma_road_m: 0.2,
    }
}

#[test]
fn best_proposal_recovers_a_box_on_the_plane() {
    for (seed, loc) in [
        (1u64, [2.1f64, 0.0, 14.3]),
        (2, [-3.2, 0.0, 8.9]),
        (3, [0.4, 0.0, 25.6]),
    ] {
        let mut rng = Rng(seed);
        let plane = RoadPlane::new(PLANE).expect("plane");
        let y = plane.y_at(loc[0] as f32, loc[2] as f32) as f64;
        let gt = Box3d::new([loc[0], y, loc[2]], 1.5, 1.6, 3.9, 0.0);
        let pts = scene(&gt, &mut rng);
        let cfg = StageConfig {
            k: 50,
            ..StageConfig::default()
        };
        let mut stage = ProposalStage::new(cfg, &car_model([-1.0, -1.0, -1.0, -0.1]), 1242, 375)
            .expect("stage");
        let mut out = vec![Proposal::default(); stage.max_output()];
        let (n, stats) = stage
            .process(&pts, PLANE, camera(), &mut out)
            .expect("process");
        assert!(n > 10, "{stats:?}");
        let best = &out[0];
        let b = Box3d::new(
            best.location.map(f64::from),
            best.size[0] as f64,
            best.size[1] as f64,
            best.size[2] as f64,
            best.yaw as f64,
        );
        let iou = box3d_iou(&b, &gt);
        assert!(iou > 0.7, "seed {seed}: best proposal {best:?} IoU {iou}");
        // Proposals come best first and respect NMS.
        for w in out[..n].windows(2) {
            assert!(w[0].energy <= w[1].energy);
        }
        for i in 0..n {
            for j in i + 1..n {
                assert!(prop3d_geometry::iou2d(&out[i].bbox2d, &out[j].bbox2d) < 0.75);
            }
        }
    }
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let mut stage = ProposalStage::new(StageConfig::default(), &car_model([-1.0; 4]), 1242, 375)
        .expect("stage");
    let mut out = vec![Proposal::default(); stage.max_output()];
    let pts = vec![
        [f32::NAN, 1.0, 5.0, 0.0],
        [1.0, f32::INFINITY, 5.0, 0.0],
        [0.0, 1.0, 1e30, 0.0],
    ];
    // Non-finite points are dropped; a plane pointing down is an error; a too-large image is an error.
    let (n, stats) = stage.process(&pts, PLANE, camera(), &mut out).expect("ok");
    assert_eq!((n, stats.build.points_in_grid), (0, 0));
    assert!(
        stage
            .process(&pts, [0.0, 1.0, 0.0, 1.65], camera(), &mut out)
            .is_err()
    );
    assert!(
        stage
            .process(&pts, [f32::NAN, -1.0, 0.0, 1.65], camera(), &mut out)
            .is_err()
    );
    let big = Camera::new(&P2, 2000, 375).expect("camera");
    assert!(stage.process(&pts, PLANE, big, &mut out).is_err());
    // An output buffer smaller than k per group is fine.
    let (n, _) = stage
        .process(&pts, PLANE, camera(), &mut out[..3])
        .expect("ok");
    assert_eq!(n, 0);
}

#[test]
fn boxes_skipped_beside_the_view_are_empty() {
    let mut rng = Rng(5);
    let gt = Box3d::new([4.0, 1.6, 6.0], 1.5, 1.6, 3.9, 0.0);
    let cam = camera();
    // Points of the scene that project inside the image, as the stage's inputs are.
    let pts: Vec<[f32; 4]> = scene(&gt, &mut rng)
        .into_iter()
        .filter(|p| {
            let (u, v, w) = cam.project(p[0], p[1], p[2]);
            w > 0.5 && (0.0..1242.0).contains(&u) && (0.0..375.0).contains(&v)
        })
        .collect();
    let spec = GridSpec {
        x_min: -12.0,
        x_max: 12.0,
        z_min: 0.0,
        z_max: 30.0,
        ..GridSpec::default()
    };
    let prior = [HeightPrior {
        mean_m: 1.5,
        sigma_m: 0.3,
    }];
    let mut g = VoxelGrids::new(spec, &prior, 1242, 375).expect("grids");
    g.build(&pts, RoadPlane::new(PLANE).expect("plane"), cam)
        .expect("build");
    let grow = sweep::grow_voxels(0.2);
    let mut skipped = 0;
    for t in [[1.5f32, 1.6, 3.9], [1.7, 0.6, 0.8]] {
        let tpl = Template {
            class: 0,
            size: t,
            cluster_size: 1,
        };
        for orient in 0..2 {
            let sh = sweep::box_shape(&g, &tpl, orient, 0, 1).expect("fits");
            for ix in 0..=g.dims().nx - sh.lx {
                let start = sweep::view_start(&g, &sh, ix, &cam);
                for iz in 0..start.min(g.dims().nz + 1 - sh.lz) {
                    skipped += 1;
                    assert!(
                        sweep::features(&g, 0, &sh, ix, iz, grow).is_none(),
                        "non-empty box skipped at ix {ix} iz {iz}"
                    );
                }
            }
        }
    }
    assert!(skipped > 1000, "{skipped}");
}

#[test]
fn fast_2d_projection_matches_the_eight_corners_and_the_geometry_crate() {
    use crate::stage::{CandidateBox, project_box};
    let cam = camera();
    let mut skewed = cam;
    skewed.p2[1] = 1e-3; // not rectified: forces the 8-corner path
    let calib = prop3d_geometry::Calibration::from_projections(&P2, &P2).expect("calib");
    let mut rng = Rng(11);
    let mut n = 0;
    for _ in 0..2000 {
        let c = CandidateBox {
            class: 0,
            template: 0,
            location: [rng.f() * 40.0 - 20.0, 1.0 + rng.f(), rng.f() * 60.0],
            size: [
                0.5 + rng.f() * 2.0,
                0.4 + rng.f() * 2.0,
                0.4 + rng.f() * 5.0,
            ],
            yaw: if rng.f() < 0.5 {
                0.0
            } else {
                std::f32::consts::FRAC_PI_2
            },
        };
        let fast = project_box(&c, &cam);
        let slow = project_box(&c, &skewed);
        if let (Some(a), Some(b)) = (fast, slow) {
            for k in 0..4 {
                assert!((a[k] - b[k]).abs() < 2.0, "{a:?} vs {b:?}");
            }
        }
        // Boxes fully in front of the camera agree with the geometry crate's projection.
        if let Some(a) = fast
            && c.location[2] - 0.5 * c.size[2].max(c.size[1]) > 1.0
        {
            let b = prop3d_geometry::Box3d::new(
                c.location.map(f64::from),
                c.size[0] as f64,
                c.size[1] as f64,
                c.size[2] as f64,
                c.yaw as f64,
            );
            if let Some(g) = b.project_to_image(&calib, 1242, 375) {
                let g = g.to_f32();
                for k in 0..4 {
                    assert!((a[k] - g[k]).abs() < 0.05, "{a:?} vs {g:?}");
                }
                n += 1;
            }
        }
    }
    assert!(n > 200, "{n}");
}

/// The ranking (block histograms, first band gathered from the blocks' regions, later bands collected
/// per group) equals the plain definition: every candidate of a group sorted by `(energy, id)`, projected,
/// and greedy NMS to `k`; with small and large bands, so that later bands are exercised too.
/// Three cars on the plane, clutter, and a car and a pedestrian group.
fn cluttered_scene_and_model() -> (Vec<[f32; 4]>, ProposalModel) {
    let mut rng = Rng(11);
    let plane = RoadPlane::new(PLANE).expect("plane");
    let mut pts = Vec::new();
    for loc in [[2.1f64, 0.0, 14.3], [-3.2, 0.0, 8.9], [0.4, 0.0, 25.6]] {
        let y = plane.y_at(loc[0] as f32, loc[2] as f32) as f64;
        pts.extend(scene(
            &Box3d::new([loc[0], y, loc[2]], 1.5, 1.6, 3.9, 0.0),
            &mut rng,
        ));
    }
    for _ in 0..2000 {
        pts.push([
            rng.f() * 20.0 - 10.0,
            rng.f() * 3.0 - 1.0,
            3.0 + rng.f() * 40.0,
            0.0,
        ]);
    }
    let mut model = car_model([-1.0, -1.0, -1.0, -0.1]);
    let mut ped = model.groups[0].clone();
    ped.name = "Pedestrian".into();
    ped.templates = vec![Template {
        class: 1,
        size: [1.75, 0.6, 0.9],
        cluster_size: 1,
    }];
    ped.prior = HeightPrior {
        mean_m: 1.0,
        sigma_m: 0.4,
    };
    ped.weights = [-0.5, -1.5, -1.0, -0.3];
    model.groups.push(ped);
    (pts, model)
}

/// A stage for `cfg` and `model` that has processed `pts` on the test plane and camera: the stage,
/// its output buffer and the number of proposals written.
fn run_stage(
    cfg: StageConfig,
    model: &ProposalModel,
    pts: &[[f32; 4]],
) -> (ProposalStage, Vec<Proposal>, usize) {
    let mut stage = ProposalStage::new(cfg, model, 1242, 375).expect("stage");
    let mut out = vec![Proposal::default(); stage.max_output()];
    let (n, _) = stage
        .process(pts, PLANE, camera(), &mut out)
        .expect("process");
    (stage, out, n)
}

#[test]
fn every_instruction_set_gives_the_same_bits() {
    let (pts, model) = cluttered_scene_and_model();
    let run = |simd: prop3d_simd::SimdChoice| {
        let cfg = StageConfig {
            k: 300,
            simd,
            ..StageConfig::default()
        };
        let (stage, out, n) = run_stage(cfg, &model, &pts);
        let d = stage.grids().dims();
        let mut energies = Vec::new();
        for s in 0..stage.slots().len() {
            for ix in 0..d.nx {
                for iz in 0..d.nz {
                    energies.push(stage.energy_of(stage.candidate_id(s, ix, iz)).to_bits());
                }
            }
        }
        let mut sums = Vec::new();
        for ix in (0..=d.nx).step_by(7) {
            for l in 0..=d.nl {
                for v in 0..stage.grids().volumes() {
                    sums.extend_from_slice(stage.grids().row(v, ix, l));
                }
            }
        }
        let props: Vec<_> = out[..n]
            .iter()
            .map(|p| {
                (
                    p.energy.to_bits(),
                    p.bbox2d.map(f32::to_bits),
                    p.location.map(f32::to_bits),
                )
            })
            .collect();
        (props, energies, sums)
    };
    let want = run(prop3d_simd::SimdChoice::Portable);
    assert!(want.0.len() > 100);
    for simd in [prop3d_simd::SimdChoice::Avx2, prop3d_simd::SimdChoice::Auto] {
        let got = run(simd);
        let isa = prop3d_simd::Isa::detect(simd);
        assert!(got.2 == want.2, "{isa:?}: accumulators differ");
        assert!(got.1 == want.1, "{isa:?}: energies differ");
        assert_eq!(got.0, want.0, "{isa:?}: proposals differ");
    }
}

#[test]
fn ranking_equals_sorting_every_candidate_then_greedy_nms() {
    let (pts, model) = cluttered_scene_and_model();
    // Small bands (later bands run), mid ones, and ones over the projection batch (`PROJECT_BATCH`).
    for (k, select_factor) in [(300usize, 1usize), (120, 40), (200, 64)] {
        let cfg = StageConfig {
            k,
            select_factor,
            ..StageConfig::default()
        };
        let (stage, out, n) = run_stage(cfg, &model, &pts);
        let mut at = 0;
        for g in 0..stage.groups() {
            // Every candidate of the group from the whole energy array (not the rows' finite spans).
            let (nx, nz) = (stage.grids().dims().nx, stage.grids().dims().nz);
            let mut all = Vec::new();
            for s in stage.group_slots(g) {
                for ix in 0..nx {
                    for iz in 0..nz {
                        let id = stage.candidate_id(s, ix, iz);
                        let e = stage.energy_of(id);
                        if e < f32::INFINITY {
                            all.push((e, id));
                        }
                    }
                }
            }
            let mut via_spans = Vec::new();
            stage.for_each_candidate(g, |id, e| via_spans.push((e, id)));
            assert_eq!(via_spans.len(), all.len(), "group {g}");
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let mut boxes = Vec::new();
            let mut energies = Vec::new();
            for &(e, id) in &all {
                let cb = stage.candidate_box(id).expect("box");
                if let Some(b) = crate::stage::project_box(&cb, &camera()) {
                    boxes.push(b);
                    energies.push(e);
                }
            }
            let kept = crate::nms::nms_reference(&boxes, 0.75, k);
            assert!(kept.len() > 20, "group {g}: {} kept", kept.len());
            let got = &out[at..at + kept.len()];
            for (p, &i) in got.iter().zip(&kept) {
                assert_eq!(p.energy.to_bits(), energies[i].to_bits(), "group {g}");
                assert_eq!(p.bbox2d, boxes[i], "group {g}");
            }
            at += kept.len();
        }
        assert_eq!(at, n);
    }
}

#[test]
fn finite_span_holds_every_finite_value() {
    let mut rng = Rng(5);
    for n in [0usize, 1, 15, 16, 17, 33, 352] {
        for trial in 0..200 {
            let density = [0.0, 0.02, 0.3, 1.0][trial % 4];
            let v: Vec<f32> = (0..n)
                .map(|_| {
                    if rng.f() < density {
                        rng.f() - 0.5
                    } else {
                        f32::INFINITY
                    }
                })
                .collect();
            let want = match (
                v.iter().position(|&e| e < f32::INFINITY),
                v.iter().rposition(|&e| e < f32::INFINITY),
            ) {
                (Some(a), Some(b)) => (a, b + 1),
                _ => (0, 0),
            };
            assert_eq!(sweep::finite_span(&v), want, "n {n} trial {trial}");
        }
    }
}

#[test]
fn sort_key_orders_as_total_cmp_then_id() {
    let mut rng = Rng(5);
    let mut v: Vec<(f32, u32)> = (0..5000)
        .map(|i| {
            let e = match i % 5 {
                0 => -0.0,
                1 => 0.0,
                2 => (rng.f() - 0.5) * 1e-30,
                _ => ((rng.f() - 0.5) * 8.0 * 64.0).round() / 64.0,
            };
            (e, (rng.f() * 1000.0) as u32)
        })
        .collect();
    v.push((f32::NEG_INFINITY, 3));
    v.push((f32::MIN, 3));
    v.push((f32::MAX, 3));
    let mut want = v.clone();
    want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v.sort_by_key(|&(e, id)| crate::stage::sort_key(e, id));
    let bits = |x: &[(f32, u32)]| x.iter().map(|p| (p.0.to_bits(), p.1)).collect::<Vec<_>>();
    assert_eq!(bits(&v), bits(&want));
}

#[test]
fn a_lidar_point_fills_the_gap_to_its_neighbouring_beams_by_range() {
    // Flat road 1.65 m below the camera; one point 1 m above it (mid-layer: layers are 0.2 m, 4 below
    // the road), near and far.
    let plane = RoadPlane::new([0.0, -1.0, 0.0, 1.65]).expect("plane");
    let y = 1.65 - 1.1;
    let occupied = |fill_deg: f32, z: f32| {
        let spec = GridSpec {
            beam_fill_deg: fill_deg,
            ..GridSpec::default()
        };
        let mut g = VoxelGrids::new(spec, &[], 1242, 375).expect("grids");
        g.build(&[[0.1, y, z, 0.0]], plane, camera())
            .expect("build")
            .occupied_voxels
    };
    // Off: a point fills its own voxel, at any range.
    assert_eq!((occupied(0.0, 10.0), occupied(0.0, 60.0)), (1, 1));
    // 0.4 degrees: +-0.035 m at 10 m stays in the voxel; +-0.21 m at 60 m reaches the next layer on
    // each side (the beams of a 64-line LIDAR are 0.42 m apart there).
    assert_eq!(occupied(0.4, 10.0), 1);
    assert_eq!(occupied(0.4, 60.0), 3);
    // Never outside the grid's layers: a point on the top layer fills downwards only.
    let spec = GridSpec {
        beam_fill_deg: 2.0,
        ..GridSpec::default()
    };
    let top = 1.65 - (spec.layers - spec.below_road_layers) as f32 * spec.voxel_m + 0.1;
    let mut g = VoxelGrids::new(spec, &[], 1242, 375).expect("grids");
    let s = g
        .build(&[[0.1, top, 60.0, 0.0]], plane, camera())
        .expect("build");
    assert!(s.occupied_voxels > 1 && s.points_in_grid == 1, "{s:?}");
}

#[test]
fn the_pipeline_fills_lidar_clouds_only() {
    use crate::daemon::{DEFAULT_LIDAR_BEAM_FILL_DEG, ProposalsSection};
    use crate::model::CloudKind;
    let s = ProposalsSection::default();
    assert_eq!(
        s.stage_config_for(CloudKind::Lidar).grid.beam_fill_deg,
        DEFAULT_LIDAR_BEAM_FILL_DEG
    );
    // Stereo points are dense: no fill, whatever the section says.
    assert_eq!(
        s.stage_config_for(CloudKind::Stereo).grid.beam_fill_deg,
        0.0
    );
}
