//! prop3d-rosbag: ROS 2 bags in MCAP storage, read and written without a ROS installation.
//!
//! - [`bag`]: a `.mcap` file or a `ros2 bag record` directory (metadata.yaml, split files in order),
//!   streamed record by record in bounded memory (`mcap`'s sans-io reader; zstd and lz4 chunks).
//! - [`schema`]: the `.msg` definitions of the types below, the full `ros2msg` text rosbag2 writes, and
//!   the check that a bag's schema (`ros2msg` with `pkg/Type` or `pkg/msg/Type` names, or `ros2idl`)
//!   has the layout the decoders expect.
//! - [`cdr`], [`msgs`]: hand-written CDR for `sensor_msgs/msg/{Image, CameraInfo, PointCloud2}`,
//!   `geometry_msgs/msg/TransformStamped` and `tf2_msgs/msg/TFMessage` (read), and those plus
//!   `vision_msgs/msg/Detection3DArray`, `visualization_msgs/msg/MarkerArray`,
//!   `foxglove_msgs/msg/ImageAnnotations` and prop3d's ground plane (write). Every length is checked
//!   against the message and the configured [`msgs::Limits`] before anything is allocated or copied.
//! - [`replay`]: frames (stereo pairs matched by header stamp within a tolerance, a LIDAR sweep, the
//!   calibration from the camera infos and the LIDAR -> camera transform) for the source stage.
//! - [`writer`]: a ROS 2 MCAP file (profile `ros2`, `cdr`, `ros2msg`), zstd chunks.
//!
//! Depends on: mcap, thiserror. Never on other prop3d crates: the source and the recorder
//! convert to and from the wire types.

pub mod bag;
pub mod cdr;
pub mod msgs;
pub mod replay;
pub mod schema;
pub mod writer;

pub use bag::{BagError, BagReader};
pub use msgs::{
    Calibration, CameraInfo, ContentError, Encoding, Header, Image, Limits, PointCloud, Stamp,
    StereoCalib, Transform,
};
pub use replay::{Frame, FrameCalib, Replay, ReplayConfig, ReplayError, ReplayStats, Topics};
pub use schema::MsgType;
pub use writer::{
    BagWriter, Box2, Box3, Compression, FrameLatency, MarkerStyle, TopicId, WriteError,
};
