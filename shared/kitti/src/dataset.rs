//! Paths of the KITTI object layout, and finding the shared data folder.

use std::path::{Path, PathBuf};

/// The KITTI object layout rooted at e.g. `kitti/object/training`: `image_2/ID.png`, `image_3/ID.png`,
/// `velodyne/ID.bin`, `calib/ID.txt`, `label_2/ID.txt`, `planes/ID.txt`, `disp_occ_0/ID.png`.
#[derive(Debug, Clone)]
pub struct ObjectLayout {
    /// The split folder (containing `image_2`, `calib`, ...).
    pub root: PathBuf,
}

impl ObjectLayout {
    /// A layout rooted at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    fn file(&self, dir: &str, id: &str, ext: &str) -> PathBuf {
        self.root.join(dir).join(format!("{id}.{ext}"))
    }

    /// Left colour image.
    pub fn image_2(&self, id: &str) -> PathBuf {
        self.file("image_2", id, "png")
    }
    /// Right colour image.
    pub fn image_3(&self, id: &str) -> PathBuf {
        self.file("image_3", id, "png")
    }
    /// Velodyne scan.
    pub fn velodyne(&self, id: &str) -> PathBuf {
        self.file("velodyne", id, "bin")
    }
    /// Calibration.
    pub fn calib(&self, id: &str) -> PathBuf {
        self.file("calib", id, "txt")
    }
    /// Ground-truth labels.
    pub fn label_2(&self, id: &str) -> PathBuf {
        self.file("label_2", id, "txt")
    }
    /// Ground plane.
    pub fn planes(&self, id: &str) -> PathBuf {
        self.file("planes", id, "txt")
    }
    /// Ground-truth disparity (stereo 2015 frames only).
    pub fn disp_occ_0(&self, id: &str) -> PathBuf {
        self.file("disp_occ_0", id, "png")
    }
}

/// Splits a command line's `DIR/ID` (a frame of an object-layout folder, e.g.
/// `.../object/training/000107`) into the folder and the frame id.
pub fn split_frame_arg(frame: &Path) -> anyhow::Result<(PathBuf, String)> {
    let id = frame
        .file_name()
        .and_then(|s| s.to_str())
        .ok_or_else(|| anyhow::anyhow!("--frame {}: expected DIR/ID", frame.display()))?
        .to_owned();
    let dir = frame
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf();
    Ok((dir, id))
}

/// Finds `shared/data/kitti` in `start` or any of its ancestors (the repo sits next to `shared/`), or the
/// folder named by the `PROP3D_KITTI` environment variable when set.
pub fn find_kitti_root(start: &Path) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PROP3D_KITTI") {
        let p = PathBuf::from(p);
        return p.is_dir().then_some(p);
    }
    start
        .ancestors()
        .map(|a| a.join("shared").join("data").join("kitti"))
        .find(|p| p.join("object").is_dir())
}

/// [`find_kitti_root`] from this crate's source folder: what tests anywhere in the workspace use.
pub fn kitti_root() -> Option<PathBuf> {
    find_kitti_root(Path::new(env!("CARGO_MANIFEST_DIR")))
}
