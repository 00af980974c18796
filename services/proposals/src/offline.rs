//! What the learning commands (`prop3d train priors|weights`) train on, without this crate knowing how it
//! is made: a [`FrameSource`] hands over a KITTI frame's cloud, road plane and camera as the running
//! pipeline computes them. `prop3d-pipeline` implements it by running the depth and ground stages'
//! processors and taking the stage's input from the depth frame with [`crate::daemon::frame_input`], the
//! function the daemon uses; so this crate depends on no other stage crate, and training sees the clouds
//! and planes the pipeline sees.

use std::path::Path;

use prop3d_config::InputMode;

use crate::grid::Camera;

/// A frame ready for the proposal stage.
#[derive(Debug, Clone)]
pub struct LoadedFrame {
    pub id: String,
    /// The cloud driving the potentials, rectified camera frame (the depth frame's stereo points in
    /// stereo mode, its LIDAR points in LIDAR and hybrid modes).
    pub points: Vec<[f32; 4]>,
    pub plane: [f32; 4],
    /// The ground stage's flags (1 valid, 2 fallback); 1 for planes from files.
    pub plane_flags: u32,
    /// The camera of the 2D boxes, as the daemon builds it from the depth frame.
    pub camera: Camera,
}

/// KITTI frames as the pipeline's proposal stage sees them, in a given input mode.
pub trait FrameSource {
    /// Frame `id` of the KITTI object folder `dir`, in `mode`.
    fn load(&mut self, dir: &Path, id: &str, mode: InputMode) -> anyhow::Result<LoadedFrame>;
}
