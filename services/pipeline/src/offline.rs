//! The frames the stages' offline code asks for, made by [`Pipeline`]: depth frames for the ground
//! stage's training and evaluation ([`DepthFrames`]), and the proposal stage's input with the pipeline's
//! own road plane for its learning commands ([`FrameSource`]).

use std::path::Path;

use anyhow::Context;
use prop3d_config::InputMode;
use prop3d_frames::{DepthFrame, DepthHeader, DepthSource};
use prop3d_ground::data::{DepthFrameRef, DepthFrames};
use prop3d_proposals::offline::{FrameSource, LoadedFrame};

use crate::compose::{Pipeline, Stages};
use crate::config::Sections;
use crate::frame::{FrameReader, Images};

/// Where the road plane comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlaneSource {
    /// The ground stage's estimate for the mode (what the running pipeline uses).
    Estimate,
    /// `planes/ID.txt` of the dataset (development only; 000000-000009 have them).
    File,
}

impl PlaneSource {
    /// The plane of frame `id` of `dir` when it comes from a file.
    pub fn fixed(self, dir: &Path, id: &str) -> anyhow::Result<Option<[f32; 4]>> {
        match self {
            Self::Estimate => Ok(None),
            Self::File => {
                let path = prop3d_kitti::ObjectLayout::new(dir).planes(id);
                let p = prop3d_kitti::read_plane(&path)?;
                Ok(Some(p.map(|v| v as f32)))
            }
        }
    }
}

/// KITTI frames through the pipeline's processors, one [`Pipeline`] per mode and set of stages (made on
/// first use and kept, with its buffers).
#[derive(Debug)]
pub struct OfflineFrames {
    sections: Sections,
    plane: PlaneSource,
    reader: FrameReader,
    pipelines: Vec<(InputMode, Stages, Pipeline)>,
    /// A depth frame made here (`--disparity`), not by a pipeline.
    header: DepthHeader,
    payload: Vec<f32>,
}

impl OfflineFrames {
    pub fn new(sections: Sections, plane: PlaneSource) -> Self {
        Self {
            sections,
            plane,
            reader: FrameReader::new(),
            pipelines: Vec::new(),
            header: DepthHeader::default(),
            payload: Vec::new(),
        }
    }

    /// Reads frame `id` of `dir` and runs `stages` of `mode` on it (`plane`: instead of the ground
    /// stage's); returns the pipeline that ran.
    fn run(
        &mut self,
        dir: &Path,
        id: &str,
        mode: InputMode,
        stages: Stages,
        plane: Option<[f32; 4]>,
    ) -> anyhow::Result<&Pipeline> {
        let k = match self
            .pipelines
            .iter()
            .position(|(m, s, _)| (*m, *s) == (mode, stages))
        {
            Some(k) => k,
            None => {
                let p = Pipeline::new(&self.sections, mode, stages)?;
                self.pipelines.push((mode, stages, p));
                self.pipelines.len() - 1
            }
        };
        let input = self.reader.read_object(
            dir,
            id,
            Images::for_mode(mode, stages.image_after_depth()),
            mode != InputMode::Stereo,
        )?;
        let p = &mut self.pipelines[k].2;
        p.process(&input, plane)
            .with_context(|| format!("frame {id} of {}", dir.display()))?;
        Ok(p)
    }

    /// A depth frame with the disparity map of a file in place of the depth stage's stereo matching:
    /// the file's map, no stereo points, the LIDAR cloud (hybrid) as the depth stage crops it, the left
    /// image.
    fn with_disparity(
        &mut self,
        dir: &Path,
        id: &str,
        mode: InputMode,
        disparity: &Path,
    ) -> anyhow::Result<DepthFrameRef<'_>> {
        self.reader
            .read_object(dir, id, Images::Left, mode == InputMode::Hybrid)?;
        let input = self.reader.input();
        let (sh, px) = input.stereo.context("left image")?;
        let d = prop3d_kitti::read_disparity_png(disparity)?;
        anyhow::ensure!(
            (d.width, d.height) == (sh.width, sh.height),
            "{}: {}x{} does not match image_2 {}x{}",
            disparity.display(),
            d.width,
            d.height,
            sh.width,
            sh.height
        );
        let c = &input.calib;
        let calib =
            prop3d_geometry::Calibration::from_arrays(&c.p2, &c.p3, &c.r0_rect, &c.tr_velo_to_cam)
                .context("calibration")?;
        let mut lidar = vec![[0f32; 4]; self.reader.scan().len()];
        let n = prop3d_depth::cloud::LidarProjector::new(&calib).project(
            self.reader.scan(),
            sh.width as usize,
            sh.height as usize,
            &self.sections.depth.cloud,
            &mut lidar,
        );
        let source = match mode {
            InputMode::Hybrid => DepthSource::Hybrid,
            _ => DepthSource::Stereo,
        };
        self.header = DepthHeader {
            frame: input.frame,
            source: source as u32,
            width: d.width,
            height: d.height,
            n_stereo_points: 0,
            n_lidar_points: n as u32,
            image_format: sh.format,
            image_width: sh.width,
            image_height: sh.height,
            focal_px: c.focal_px(),
            baseline_m: c.baseline_m(),
            calib: *c,
        };
        self.payload.clear();
        self.payload.extend_from_slice(&d.data);
        self.payload.extend(lidar[..n].iter().flatten());
        DepthFrame::append_image(&mut self.payload, &px[..sh.image_bytes()]);
        Ok(DepthFrameRef {
            header: &self.header,
            payload: &self.payload,
        })
    }
}

impl DepthFrames for OfflineFrames {
    fn depth_frame(
        &mut self,
        dir: &Path,
        id: &str,
        mode: InputMode,
        disparity: Option<&Path>,
    ) -> anyhow::Result<DepthFrameRef<'_>> {
        match disparity {
            Some(d) if mode != InputMode::Lidar => self.with_disparity(dir, id, mode, d),
            _ => self
                .run(dir, id, mode, Stages::DEPTH, None)?
                .depth_frame()
                .context("no depth frame"),
        }
    }
}

impl FrameSource for OfflineFrames {
    fn load(&mut self, dir: &Path, id: &str, mode: InputMode) -> anyhow::Result<LoadedFrame> {
        let fixed = self.plane.fixed(dir, id)?;
        let stages = if fixed.is_some() {
            Stages::DEPTH
        } else {
            Stages::GROUND
        };
        let p = self.run(dir, id, mode, stages, fixed)?;
        let depth = p.depth_frame().context("no depth frame")?;
        let (points, camera) = prop3d_proposals::daemon::frame_input(
            depth.header,
            depth.payload,
            prop3d_proposals::daemon::cloud_kind(mode),
            p.proposals_image(),
        )
        .with_context(|| format!("frame {id}: the proposal stage's input"))?;
        let plane = p.plane().context("no road plane")?;
        Ok(LoadedFrame {
            id: id.to_owned(),
            points: points.to_vec(),
            plane: [
                plane.normal[0],
                plane.normal[1],
                plane.normal[2],
                plane.offset,
            ],
            plane_flags: p.ground().map_or(plane.flags, |g| g.flags),
            camera,
        })
    }
}
