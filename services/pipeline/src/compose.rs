//! [`Pipeline`]: the stages' processors one after another in this process, on the messages the daemons
//! exchange. The only place in the workspace where the processors are composed: `prop3d run
//! --in-process`, the offline commands and the training data all go through it.

use std::time::Instant;

use anyhow::{Context, anyhow};
use prop3d_config::InputMode;
use prop3d_depth::stage::DepthProcessor;
use prop3d_frames::{DepthHeader, Detection, GroundPlane, Proposal};
use prop3d_ground::GroundOutput;
use prop3d_ground::data::DepthFrameRef;
use prop3d_scoring::{FrameInput, Scorer};

use crate::config::Sections;
use crate::frame::Input;

/// Which stages run (the source is the caller's [`crate::FrameReader`], the sink the caller's output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stages {
    pub depth: bool,
    pub ground: bool,
    pub proposals: bool,
    pub scoring: bool,
}

impl Stages {
    /// Depth alone.
    pub const DEPTH: Self = Self {
        depth: true,
        ground: false,
        proposals: false,
        scoring: false,
    };
    /// Depth and ground.
    pub const GROUND: Self = Self {
        ground: true,
        ..Self::DEPTH
    };
    /// Depth, ground and proposals.
    pub const PROPOSALS: Self = Self {
        proposals: true,
        ..Self::GROUND
    };
    /// Every stage.
    pub const ALL: Self = Self {
        scoring: true,
        ..Self::PROPOSALS
    };

    /// The stages named in `[pipeline] stages`.
    pub fn from_names(names: &[String]) -> Self {
        let has = |n: &str| names.iter().any(|s| s == n);
        Self {
            depth: has("depth"),
            ground: has("ground"),
            proposals: has("proposals"),
            scoring: has("scoring"),
        }
    }

    /// Whether a stage after depth reads the left image the depth frame carries.
    pub fn image_after_depth(&self) -> bool {
        self.scoring
    }
}

/// Each stage's time on the last frame (ns; 0 for a stage that did not run).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTimes {
    pub depth_ns: u64,
    pub ground_ns: u64,
    pub proposals_ns: u64,
}

/// The processors of the stages that run, and the last frame's messages between them.
#[derive(Debug)]
pub struct Pipeline {
    mode: InputMode,
    /// `[proposals] image_width/height`: the proposal stage's camera size when the depth frame has no
    /// disparity map (LIDAR mode).
    proposals_image: (u32, u32),
    depth: Option<DepthProcessor>,
    ground: Option<prop3d_ground::daemon::Processor>,
    proposals: Option<prop3d_proposals::daemon::Processor>,
    scorer: Option<Scorer>,
    /// The last depth frame, as the depth daemon writes it into shared memory.
    header: DepthHeader,
    payload: Vec<f32>,
    has_depth: bool,
    ground_out: Option<GroundOutput>,
    plane: Option<GroundPlane>,
    n_proposals: usize,
    /// The proposal stage's output buffer (the daemon writes into its loan instead).
    boxes: Vec<Proposal>,
    detections: Vec<Detection>,
}

impl Pipeline {
    /// The processors of `stages` in `mode`, configured by `sections` as the daemons are (`new`
    /// allocates everything, as each daemon's does).
    pub fn new(sections: &Sections, mode: InputMode, stages: Stages) -> anyhow::Result<Self> {
        anyhow::ensure!(
            stages.depth || !(stages.ground || stages.proposals),
            "ground and proposals need the depth stage"
        );
        anyhow::ensure!(
            stages.proposals || !stages.scoring,
            "scoring needs the proposal stage"
        );
        let depth = stages
            .depth
            .then(|| DepthProcessor::new(sections.depth.clone(), mode))
            .transpose()
            .context("[depth]")?;
        let ground = stages
            .ground
            .then(|| prop3d_ground::daemon::Processor::new(&sections.ground, mode))
            .transpose()
            .context("[ground]")?;
        let proposals = stages
            .proposals
            .then(|| prop3d_proposals::daemon::Processor::new(&sections.proposals, mode))
            .transpose()
            .context("[proposals]")?;
        let scorer = if stages.scoring {
            let s = &sections.scoring;
            let model = s.model_path();
            Some(
                Scorer::load(&model, &s.params, s.ort_library.as_deref())
                    .with_context(|| format!("[scoring] model {}", model.display()))?,
            )
        } else {
            None
        };
        Ok(Self {
            mode,
            proposals_image: (
                sections.proposals.image_width,
                sections.proposals.image_height,
            ),
            depth,
            ground,
            proposals,
            scorer,
            header: DepthHeader::default(),
            payload: Vec::new(),
            has_depth: false,
            ground_out: None,
            plane: None,
            n_proposals: 0,
            boxes: Vec::new(),
            detections: Vec::with_capacity(16384),
        })
    }

    pub fn mode(&self) -> InputMode {
        self.mode
    }

    /// `[proposals] image_width/height`.
    pub fn proposals_image(&self) -> (u32, u32) {
        self.proposals_image
    }

    /// Runs depth, ground and proposals (those that are on) on one frame. `plane`: a road plane to use
    /// instead of the ground stage's (development: `planes/ID.txt`); the ground stage then does not run.
    pub fn process(
        &mut self,
        input: &Input<'_>,
        plane: Option<[f32; 4]>,
    ) -> anyhow::Result<StageTimes> {
        let mut t = StageTimes::default();
        self.has_depth = false;
        self.ground_out = None;
        self.plane = None;
        self.n_proposals = 0;
        self.detections.clear();
        let Some(d) = self.depth.as_mut() else {
            return Ok(t);
        };
        let t0 = Instant::now();
        anyhow::ensure!(
            self.mode == InputMode::Lidar || input.stereo.is_some(),
            "{:?} mode needs the stereo pair",
            self.mode
        );
        anyhow::ensure!(
            self.mode == InputMode::Stereo || input.lidar.is_some(),
            "{:?} mode needs the LIDAR scan",
            self.mode
        );
        // The image travels with the frame (wire v2): the depth daemon carries on the stereo message's
        // left image, in LIDAR mode the left image the source publishes for a scoring stage. The frame
        // is written as the daemon writes it into its loan.
        let depth_input = prop3d_depth::stage::DepthInput {
            stereo: input.stereo,
            lidar: input.lidar.filter(|_| self.mode != InputMode::Stereo),
        };
        self.header = d
            .frame_into(input.frame, &depth_input, &mut self.payload)
            .map_err(|e| anyhow!("depth: {e}"))?;
        self.has_depth = true;
        t.depth_ns = t0.elapsed().as_nanos() as u64;
        let plane = match plane {
            Some(p) => GroundPlane {
                normal: [p[0], p[1], p[2]],
                offset: p[3],
                flags: GroundPlane::VALID,
                ..GroundPlane::default()
            },
            None => {
                let Some(g) = self.ground.as_mut() else {
                    return Ok(t);
                };
                let t0 = Instant::now();
                let out = g
                    .estimate(&self.header, &self.payload)
                    .map_err(|e| anyhow!("ground: {e}"))?;
                t.ground_ns = t0.elapsed().as_nanos() as u64;
                self.ground_out = Some(out);
                prop3d_ground::daemon::to_wire(&out)
            }
        };
        self.plane = Some(plane);
        if let Some(p) = self.proposals.as_mut() {
            let t0 = Instant::now();
            self.boxes.resize(p.max_output(), Proposal::default());
            self.n_proposals = p
                .propose(&self.header, &self.payload, &[plane], &mut self.boxes)
                .map_err(|e| anyhow!("proposals: {e}"))?;
            t.proposals_ns = t0.elapsed().as_nanos() as u64;
        }
        Ok(t)
    }

    /// Scores the last frame's proposals with the scoring stage's `Scorer` (its input as the scoring
    /// daemon builds it from the depth frame and the ground plane).
    pub fn score(&mut self) -> anyhow::Result<prop3d_scoring::scorer::ScoreStats> {
        let sc = self
            .scorer
            .as_mut()
            .context("no scoring stage in this pipeline")?;
        anyhow::ensure!(self.has_depth, "no frame processed");
        let plane = self.plane.context("no road plane for scoring")?;
        let view = prop3d_frames::DepthFrame::view(&self.header, &self.payload)?;
        let hha = sc.info().channels == prop3d_scoring::contract::Channels::RgbHha;
        let input = FrameInput::of_depth(
            &view,
            hha,
            Some([
                plane.normal[0],
                plane.normal[1],
                plane.normal[2],
                plane.offset,
            ]),
        );
        let props = &self.boxes[..self.n_proposals];
        sc.score(&input, props, &mut self.detections)
            .map_err(|e| anyhow!("scoring: {e}"))
    }

    /// The last depth frame (header and payload, as the depth daemon publishes it).
    pub fn depth_frame(&self) -> Option<DepthFrameRef<'_>> {
        self.has_depth.then_some(DepthFrameRef {
            header: &self.header,
            payload: &self.payload,
        })
    }

    /// The ground stage's output for the last frame (`None` with a given plane or without the stage).
    pub fn ground(&self) -> Option<&GroundOutput> {
        self.ground_out.as_ref()
    }

    /// The road plane the proposal stage got (ground's, or the given one).
    pub fn plane(&self) -> Option<GroundPlane> {
        self.plane
    }

    /// The last frame's proposals, best first within each class.
    pub fn proposals(&self) -> &[Proposal] {
        &self.boxes[..self.n_proposals]
    }

    /// The last [`Pipeline::score`]'s detections.
    pub fn detections(&self) -> &[Detection] {
        &self.detections
    }

    /// The scoring stage's scorer (model information, `set_top_n`).
    pub fn scorer_mut(&mut self) -> Option<&mut Scorer> {
        self.scorer.as_mut()
    }
}
