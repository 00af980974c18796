//! Phase timings of the proposal stage on one real frame, minimum over repetitions (robust on a busy
//! machine), and the p50 / max of the whole stage. The cloud is the depth stage's LIDAR cloud (its
//! processor, default `[depth]`), the plane `planes/ID.txt`, so that only this stage is timed:
//! `cargo run --release -p prop3d-pipeline --example proposals_profile -- [ID] [REPS]`.

use prop3d_config::InputMode;
use prop3d_frames::Proposal;
use prop3d_pipeline::{OfflineFrames, PlaneSource, Sections};
use prop3d_proposals::offline::FrameSource;
use prop3d_proposals::{ProposalModel, ProposalStage, StageConfig, Variant};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let id = args.get(1).map(String::as_str).unwrap_or("000001");
    let reps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(10);
    let root = prop3d_kitti::kitti_root()
        .ok_or_else(|| anyhow::anyhow!("no kitti"))?
        .join("object/training");
    let f = OfflineFrames::new(Sections::default(), PlaneSource::File).load(
        &root,
        id,
        InputMode::Lidar,
    )?;
    let (points, plane, cam) = (f.points, f.plane, f.camera);
    let model = ProposalModel::load(
        &prop3d_proposals::model::default_model_dir(),
        Variant::ClassDependent,
        prop3d_proposals::model::CloudKind::Lidar,
    )?;
    let mut stage = ProposalStage::new(StageConfig::default(), &model, 1242, 376)?;
    let mut out = vec![Proposal::default(); stage.max_output()];
    let mut best = [f64::INFINITY; 9];
    let mut totals = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = std::time::Instant::now();
        let (_, s) = stage.process(&points, plane, cam, &mut out)?;
        let total = t.elapsed().as_secs_f64();
        totals.push(total);
        for (b, v) in best.iter_mut().zip([
            total,
            s.t_grids_s,
            s.t_score_s,
            s.t_nms_s,
            s.t_hist_s,
            s.t_collect_s,
            s.t_sort_s,
            s.t_offer_s,
            s.t_offer_max_s,
        ]) {
            *b = b.min(v);
        }
    }
    totals.sort_by(f64::total_cmp);
    let p50 = totals.get(totals.len() / 2).copied().unwrap_or(0.0);
    let max = totals.last().copied().unwrap_or(0.0);
    println!(
        "{id}: {} points, threads {}: min over {reps}: total {:.1} ms, grids {:.1}, scoring {:.1}, rank+nms {:.1} (hist {:.1}, collect {:.1}, sort {:.1}, offers {:.1} summed over groups; slowest group's offers {:.1}); total p50 {:.1} max {:.1}",
        points.len(),
        rayon::current_num_threads(),
        best[0] * 1e3,
        best[1] * 1e3,
        best[2] * 1e3,
        best[3] * 1e3,
        best[4] * 1e3,
        best[5] * 1e3,
        best[6] * 1e3,
        best[7] * 1e3,
        best[8] * 1e3,
        p50 * 1e3,
        max * 1e3
    );
    Ok(())
}
