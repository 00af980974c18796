//! A KITTI frame read as the source stage publishes it: the stereo message (left and right image, or the
//! left image alone) and the LIDAR message, with the calibration in their headers. Buffers are kept
//! between frames and grown only by a larger frame.

use std::path::Path;

use anyhow::Context;
use prop3d_config::InputMode;
use prop3d_frames::{Calib, FrameHeader, LidarHeader, LidarPoint, PixelFormat, StereoHeader};
use prop3d_source::{FrameFiles, Layout};

/// Which images a frame needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Images {
    /// None (LIDAR mode without a scoring stage).
    None,
    /// The left image alone (LIDAR mode with a scoring stage: what the source publishes then).
    Left,
    /// Left and right (stereo and hybrid modes).
    Pair,
}

impl Images {
    /// What the source publishes in `mode`, with or without a stage that needs the image after depth.
    pub fn for_mode(mode: InputMode, image_after_depth: bool) -> Self {
        match mode {
            InputMode::Lidar if image_after_depth => Self::Left,
            InputMode::Lidar => Self::None,
            InputMode::Stereo | InputMode::Hybrid => Self::Pair,
        }
    }
}

/// One frame's messages, borrowed from a [`FrameReader`].
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    pub frame: FrameHeader,
    pub calib: Calib,
    /// `StereoFrame` header and payload (views 2: left then right; views 1: the left image).
    pub stereo: Option<(&'a StereoHeader, &'a [u8])>,
    /// `LidarScan` header and payload (Velodyne frame).
    pub lidar: Option<(&'a LidarHeader, &'a [LidarPoint])>,
}

/// Reads frames into reusable buffers.
#[derive(Debug, Default)]
pub struct FrameReader {
    pixels: Vec<u8>,
    scan: Vec<[f32; 4]>,
    points: Vec<LidarPoint>,
    stereo: Option<StereoHeader>,
    lidar: Option<LidarHeader>,
    calib: Calib,
    frame: FrameHeader,
}

impl FrameReader {
    pub fn new() -> Self {
        Self::default()
    }

    /// Frame `id` of the KITTI object-layout folder `dir` (`image_2`, `image_3`, `velodyne`, `calib`; the
    /// KITTI road layout has the same names). `lidar`: read the Velodyne scan. The frame header has
    /// frame id 0 (the ground stage seeds its RANSAC with a constant, online as offline, so a plane
    /// does not depend on where its frame is in a list).
    pub fn read_object(
        &mut self,
        dir: &Path,
        id: &str,
        images: Images,
        lidar: bool,
    ) -> anyhow::Result<Input<'_>> {
        let l = prop3d_kitti::ObjectLayout::new(dir);
        let files = FrameFiles {
            id: id.to_owned(),
            left: l.image_2(id),
            right: l.image_3(id),
            velodyne: l.velodyne(id),
            calib: l.calib(id),
        };
        let mut frame = FrameHeader::new(0, 0);
        frame.sample_id = id.parse().unwrap_or(FrameHeader::LIVE);
        self.read(&files, Layout::Object, images, lidar, frame)
            .with_context(|| format!("frame {id} of {}", dir.display()))
    }

    /// The files of one frame (as the source lists them) in `layout`, with header `frame`.
    pub fn read(
        &mut self,
        f: &FrameFiles,
        layout: Layout,
        images: Images,
        lidar: bool,
        frame: FrameHeader,
    ) -> anyhow::Result<Input<'_>> {
        self.frame = frame;
        self.calib = prop3d_source::read_calib(layout, &f.calib)?;
        self.stereo = None;
        self.lidar = None;
        if images != Images::None {
            let (w, h, c) = prop3d_kitti::png_info(&f.left)?;
            let n = (w * h * c) as usize;
            let views = if images == Images::Pair {
                let b = prop3d_kitti::png_info(&f.right)?;
                prop3d_kitti::check_pair(&f.left, &f.right, (w, h, c), b)?;
                self.pixels.resize(2 * n, 0);
                prop3d_kitti::decode_stereo_pair_into(&f.left, &f.right, &mut self.pixels)?;
                2
            } else {
                self.pixels.resize(n, 0);
                prop3d_kitti::decode_png_into(&f.left, &mut self.pixels)?;
                1
            };
            let format = if c == 3 {
                PixelFormat::Rgb8
            } else {
                PixelFormat::Gray8
            };
            self.stereo = Some(StereoHeader {
                frame,
                width: w,
                height: h,
                format: format as u32,
                views,
                calib: self.calib,
            });
        }
        if lidar {
            prop3d_kitti::read_velodyne_into(&f.velodyne, &mut self.scan)?;
            self.points.clear();
            self.points.extend(self.scan.iter().map(|p| LidarPoint {
                x: p[0],
                y: p[1],
                z: p[2],
                reflectance: p[3],
            }));
            self.lidar = Some(LidarHeader {
                frame,
                n_points: self.points.len() as u32,
                _reserved: 0,
                calib: self.calib,
            });
        }
        Ok(self.input())
    }

    /// The messages of the frame read last.
    pub fn input(&self) -> Input<'_> {
        Input {
            frame: self.frame,
            calib: self.calib,
            stereo: self.stereo.as_ref().map(|h| (h, &self.pixels[..])),
            lidar: self.lidar.as_ref().map(|h| (h, &self.points[..])),
        }
    }

    /// The Velodyne scan of the frame read last (`[x, y, z, reflectance]`, Velodyne frame).
    pub fn scan(&self) -> &[[f32; 4]] {
        if self.lidar.is_some() {
            &self.scan
        } else {
            &[]
        }
    }
}
