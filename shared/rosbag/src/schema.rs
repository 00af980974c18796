//! The message definitions this crate reads and writes, as ROS 2 `.msg` text, and the check that a bag's
//! schema describes the layout the hand-written CDR code expects.
//!
//! A bag written by rosbag2 stores each channel's schema as the full definition of its type: the type's
//! own `.msg` text, then every type it depends on, each after a line of 80 `=` and a `MSG: pkg/Type` line
//! (`ros2msg`), or the same in IDL (`ros2idl`, with `IDL: pkg/msg/Type`). [`definition`] writes that form;
//! [`check`] parses a schema of either encoding and compares the fields of the top-level type (names and
//! types, with `pkg/Type`, `pkg/msg/Type` and IDL's `pkg::msg::Type` all meaning the same) with the ones
//! below, so that a message whose schema only claims a type name is refused with the field that differs.

/// A type this crate knows, by its ROS 2 name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MsgType {
    Image,
    CameraInfo,
    PointCloud2,
    TransformStamped,
    TfMessage,
    Detection3DArray,
    MarkerArray,
    ImageAnnotations,
    /// prop3d's ground plane (`prop3d_msgs/msg/GroundPlane`, defined here).
    GroundPlane,
    /// prop3d's exact calibration of a frame (`prop3d_msgs/msg/Calibration`): the rectified projections,
    /// the rectifying rotation and LIDAR -> camera as KITTI gives them, which a `CameraInfo` and a
    /// quaternion transform cannot carry bit for bit.
    Calibration,
    /// prop3d's stage stamps of a frame (`prop3d_msgs/msg/FrameLatency`).
    FrameLatency,
}

impl MsgType {
    /// The name as rosbag2 writes it into a schema (`pkg/msg/Type`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Image => "sensor_msgs/msg/Image",
            Self::CameraInfo => "sensor_msgs/msg/CameraInfo",
            Self::PointCloud2 => "sensor_msgs/msg/PointCloud2",
            Self::TransformStamped => "geometry_msgs/msg/TransformStamped",
            Self::TfMessage => "tf2_msgs/msg/TFMessage",
            Self::Detection3DArray => "vision_msgs/msg/Detection3DArray",
            Self::MarkerArray => "visualization_msgs/msg/MarkerArray",
            Self::ImageAnnotations => "foxglove_msgs/msg/ImageAnnotations",
            Self::GroundPlane => "prop3d_msgs/msg/GroundPlane",
            Self::Calibration => "prop3d_msgs/msg/Calibration",
            Self::FrameLatency => "prop3d_msgs/msg/FrameLatency",
        }
    }

    /// The short name (`pkg/Type`) used inside definitions.
    fn short(self) -> String {
        normalize_name(self.name())
    }

    /// Whether a schema name means this type (`pkg/msg/Type` or `pkg/Type`).
    pub fn is_named(self, schema_name: &str) -> bool {
        normalize_name(schema_name.trim()) == self.short()
    }

    /// The full `ros2msg` definition, dependencies included, as rosbag2 writes it.
    pub fn definition(self) -> String {
        definition(&self.short())
    }
}

/// `pkg/msg/Type` and `pkg/Type` to `pkg/Type`; `pkg::msg::Type` (IDL) too.
fn normalize_name(name: &str) -> String {
    let name = name.replace("::", "/");
    let parts: Vec<&str> = name.split('/').filter(|p| !p.is_empty()).collect();
    match parts.as_slice() {
        [pkg, "msg", ty] => format!("{pkg}/{ty}"),
        [pkg, ty] => format!("{pkg}/{ty}"),
        _ => name.to_string(),
    }
}

/// The `.msg` text of every type this crate writes or checks (comments left out; constants kept).
/// The texts are those of ROS 2 Humble and later (`common_interfaces` 4.x, `vision_msgs` 4.x,
/// `foxglove_msgs` 3.x).
const TEXTS: &[(&str, &str)] = &[
    ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n"),
    ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n"),
    (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    (
        "std_msgs/ColorRGBA",
        "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    ),
    ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    ),
    (
        "geometry_msgs/Pose",
        "Point position\nQuaternion orientation\n",
    ),
    (
        "geometry_msgs/PoseWithCovariance",
        "Pose pose\nfloat64[36] covariance\n",
    ),
    (
        "geometry_msgs/Transform",
        "Vector3 translation\nQuaternion rotation\n",
    ),
    (
        "geometry_msgs/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    ),
    (
        "tf2_msgs/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "sensor_msgs/Image",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n\
         uint32 step\nuint8[] data\n",
    ),
    (
        "sensor_msgs/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n",
    ),
    (
        "sensor_msgs/RegionOfInterest",
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    ),
    (
        "sensor_msgs/CameraInfo",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n\
         float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n\
         RegionOfInterest roi\n",
    ),
    (
        "sensor_msgs/PointField",
        "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\n\
         uint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\n\
         uint8  datatype\nuint32 count\n",
    ),
    (
        "sensor_msgs/PointCloud2",
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool    is_bigendian\n\
         uint32  point_step\nuint32  row_step\nuint8[] data\nbool is_dense\n",
    ),
    ("visualization_msgs/UVCoordinate", "float32 u\nfloat32 v\n"),
    (
        "visualization_msgs/MeshFile",
        "string filename\nuint8[] data\n",
    ),
    (
        "visualization_msgs/Marker",
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n\
         int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n\
         int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n\
         int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n\
         std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n\
         geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n\
         builtin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n\
         std_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\n\
         UVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nMeshFile mesh_file\n\
         bool mesh_use_embedded_materials\n",
    ),
    ("visualization_msgs/MarkerArray", "Marker[] markers\n"),
    (
        "vision_msgs/ObjectHypothesis",
        "string class_id\nfloat64 score\n",
    ),
    (
        "vision_msgs/ObjectHypothesisWithPose",
        "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    ),
    (
        "vision_msgs/BoundingBox3D",
        "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    ),
    (
        "vision_msgs/Detection3D",
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox3D bbox\nstring id\n",
    ),
    (
        "vision_msgs/Detection3DArray",
        "std_msgs/Header header\nDetection3D[] detections\n",
    ),
    ("foxglove_msgs/Point2", "float64 x\nfloat64 y\n"),
    (
        "foxglove_msgs/Color",
        "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n",
    ),
    (
        "foxglove_msgs/CircleAnnotation",
        "builtin_interfaces/Time timestamp\nfoxglove_msgs/Point2 position\nfloat64 diameter\n\
         float64 thickness\nfoxglove_msgs/Color fill_color\nfoxglove_msgs/Color outline_color\n",
    ),
    (
        "foxglove_msgs/PointsAnnotation",
        "uint8 UNKNOWN=0\nuint8 POINTS=1\nuint8 LINE_LOOP=2\nuint8 LINE_STRIP=3\nuint8 LINE_LIST=4\n\
         builtin_interfaces/Time timestamp\nuint8 type\nfoxglove_msgs/Point2[] points\n\
         foxglove_msgs/Color outline_color\nfoxglove_msgs/Color[] outline_colors\n\
         foxglove_msgs/Color fill_color\nfloat64 thickness\n",
    ),
    (
        "foxglove_msgs/TextAnnotation",
        "builtin_interfaces/Time timestamp\nfoxglove_msgs/Point2 position\nstring text\n\
         float64 font_size\nfoxglove_msgs/Color text_color\nfoxglove_msgs/Color background_color\n",
    ),
    (
        "foxglove_msgs/ImageAnnotations",
        "foxglove_msgs/CircleAnnotation[] circles\nfoxglove_msgs/PointsAnnotation[] points\n\
         foxglove_msgs/TextAnnotation[] texts\n",
    ),
    (
        "prop3d_msgs/GroundPlane",
        "std_msgs/Header header\ngeometry_msgs/Vector3 normal\nfloat64 offset\nfloat64 sigma\n\
         float64 inlier_fraction\nuint32 flags\n",
    ),
    (
        "prop3d_msgs/Calibration",
        "std_msgs/Header header\nfloat64[12] p_left\nfloat64[12] p_right\nfloat64[9] r_rect\n\
         float64[12] lidar_to_camera\n",
    ),
    (
        "prop3d_msgs/FrameLatency",
        "std_msgs/Header header\nuint64 frame_id\nuint64 source_seq\nuint64 sample_id\n\
         uint64 sensor_ts_ns\nfloat64 end_to_end_ms\nstring[] stages\nuint64[] received_ns\n\
         uint64[] published_ns\n",
    ),
];

fn text_of(short: &str) -> Option<&'static str> {
    TEXTS.iter().find(|(n, _)| *n == short).map(|(_, t)| *t)
}

/// The 80 `=` line rosbag2 puts before each dependency.
pub const SEPARATOR: &str =
    "================================================================================";

/// The full definition of `short` (`pkg/Type`) with its dependencies, each once, depth first.
fn definition(short: &str) -> String {
    let mut order = Vec::new();
    collect_deps(short, &mut order);
    let mut out = String::from(text_of(short).unwrap_or_default());
    for dep in order.iter().skip(1) {
        out.push_str(SEPARATOR);
        out.push_str("\nMSG: ");
        out.push_str(dep);
        out.push('\n');
        out.push_str(text_of(dep).unwrap_or_default());
    }
    out
}

fn collect_deps(short: &str, order: &mut Vec<String>) {
    if order.iter().any(|o| o == short) {
        return;
    }
    order.push(short.to_string());
    let pkg = short.split('/').next().unwrap_or_default();
    for f in parse_msg_fields(text_of(short).unwrap_or_default(), pkg) {
        if !is_primitive(&f.base) {
            collect_deps(&f.base, order);
        }
    }
}

/// One field of a definition, normalised.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Field {
    /// A primitive (`uint8`, `float64`, `string`, ...) or `pkg/Type`.
    base: String,
    /// `""`, `"[]"` (unbounded or bounded sequence) or `"[N]"`.
    array: String,
    name: String,
}

impl std::fmt::Display for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{} {}", self.base, self.array, self.name)
    }
}

const PRIMITIVES: &[&str] = &[
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float32",
    "float64", "string", "wstring",
];

fn is_primitive(base: &str) -> bool {
    PRIMITIVES.contains(&base)
}

/// A `.msg` type token's base to its normal form, in package `pkg`.
fn msg_base(base: &str, pkg: &str) -> String {
    // Bounded strings (`string<=10`) read as strings.
    let base = base.split("<=").next().unwrap_or(base);
    match base {
        "byte" | "char" => "uint8".into(),
        "time" => "builtin_interfaces/Time".into(),
        "duration" => "builtin_interfaces/Duration".into(),
        "Header" => "std_msgs/Header".into(),
        b if is_primitive(b) => b.into(),
        b if b.contains('/') => normalize_name(b),
        b => format!("{pkg}/{b}"),
    }
}

fn array_suffix(s: &str) -> String {
    match s.trim() {
        "" => String::new(),
        "[]" => "[]".into(),
        a if a.starts_with("[<=") => "[]".into(),
        a => a.into(),
    }
}

/// The fields (not the constants) of one `.msg` section.
fn parse_msg_fields(text: &str, pkg: &str) -> Vec<Field> {
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let mut it = line.splitn(2, char::is_whitespace);
        let (Some(ty), Some(rest)) = (it.next(), it.next()) else {
            continue;
        };
        let rest = rest.trim_start();
        let name_end = rest
            .find(|c: char| c.is_whitespace() || c == '=')
            .unwrap_or(rest.len());
        let name = &rest[..name_end];
        if rest[name_end..].trim_start().starts_with('=') {
            continue; // a constant
        }
        let (base, array) = match ty.find('[') {
            Some(i) => (&ty[..i], &ty[i..]),
            None => (ty, ""),
        };
        out.push(Field {
            base: msg_base(base, pkg),
            array: array_suffix(array),
            name: name.to_string(),
        });
    }
    out
}

/// Splits a `ros2msg` schema into its sections: (`pkg/Type` or `""` for the top level, text).
fn msg_sections(text: &str) -> Vec<(String, String)> {
    let mut out = vec![(String::new(), String::new())];
    let mut lines = text.lines().peekable();
    while let Some(line) = lines.next() {
        if line.starts_with("====") && line.trim_end().chars().all(|c| c == '=') {
            let name = lines
                .next()
                .and_then(|l| l.trim().strip_prefix("MSG:"))
                .map(|n| normalize_name(n.trim()))
                .unwrap_or_default();
            out.push((name, String::new()));
            continue;
        }
        if let Some(last) = out.last_mut() {
            last.1.push_str(line);
            last.1.push('\n');
        }
    }
    out
}

/// The IDL type of a struct member to its normal form.
fn idl_type(ty: &str, typedefs: &[(String, Field)]) -> Option<(String, String)> {
    let ty = ty.trim();
    if let Some(inner) = ty.strip_prefix("sequence<") {
        let inner = inner.trim_end_matches('>');
        let elem = inner.split(',').next().unwrap_or_default();
        let (base, _) = idl_type(elem, typedefs)?;
        return Some((base, "[]".into()));
    }
    if let Some((_, f)) = typedefs.iter().find(|(n, _)| n == ty) {
        return Some((f.base.clone(), f.array.clone()));
    }
    let base = match ty {
        "boolean" => "bool",
        "octet" | "uint8" | "char" => "uint8",
        "int8" => "int8",
        "uint16" | "unsigned short" => "uint16",
        "int16" | "short" => "int16",
        "uint32" | "unsigned long" => "uint32",
        "int32" | "long" => "int32",
        "uint64" | "unsigned long long" => "uint64",
        "int64" | "long long" => "int64",
        "float" => "float32",
        "double" => "float64",
        t if t == "string" || t.starts_with("string<") => "string",
        t if t == "wstring" || t.starts_with("wstring<") => "wstring",
        t if t.contains("::") => return Some((normalize_name(t), String::new())),
        _ => return None,
    };
    Some((base.into(), String::new()))
}

/// The members of `struct <ty>` in an IDL schema (all its sections), with typedefs resolved.
fn parse_idl_struct(text: &str, ty: &str) -> Option<Vec<Field>> {
    // Strip comments and annotations (`@verbatim (...)`, `@default (value=...)`), which may span lines.
    let mut clean = String::new();
    for line in text.lines() {
        let l = line.split("//").next().unwrap_or_default();
        clean.push_str(l);
        clean.push('\n');
    }
    let clean = strip_annotations(&clean);
    let mut typedefs: Vec<(String, Field)> = Vec::new();
    for stmt in clean.split(';') {
        let s = stmt.trim();
        // The statement may follow a `module x {` on the same stretch of text.
        let s = s.rsplit(['{', '}']).next().unwrap_or(s).trim();
        if let Some(def) = s.strip_prefix("typedef ") {
            let def = def.trim();
            let split = def.rfind(char::is_whitespace)?;
            let (t, name) = (&def[..split], def[split..].trim());
            let (name, array) = match name.find('[') {
                Some(i) => (&name[..i], name[i..].to_string()),
                None => (name, String::new()),
            };
            let (base, inner_array) = idl_type(t, &typedefs)?;
            let array = if array.is_empty() { inner_array } else { array };
            typedefs.push((
                name.to_string(),
                Field {
                    base,
                    array,
                    name: String::new(),
                },
            ));
        }
    }
    let open = format!("struct {ty}");
    let start = clean
        .match_indices(&open)
        .find(|(i, _)| clean[i + open.len()..].trim_start().starts_with('{'))?
        .0;
    let body_start = start + clean[start..].find('{')? + 1;
    let body_end = body_start + clean[body_start..].find('}')?;
    let mut out = Vec::new();
    for stmt in clean[body_start..body_end].split(';') {
        let s = stmt.trim();
        if s.is_empty() {
            continue;
        }
        let split = s.rfind(char::is_whitespace)?;
        let (t, name) = (&s[..split], s[split..].trim());
        let (name, array) = match name.find('[') {
            Some(i) => (&name[..i], name[i..].to_string()),
            None => (name, String::new()),
        };
        let (base, inner) = idl_type(t, &typedefs)?;
        out.push(Field {
            base,
            array: if array.is_empty() { inner } else { array },
            name: name.to_string(),
        });
    }
    Some(out)
}

fn strip_annotations(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let b = s.as_bytes();
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'@' {
            // `@name` then optional whitespace and a parenthesised, possibly quoted, argument list.
            i += 1;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == b'_') {
                i += 1;
            }
            let mut j = i;
            while j < b.len() && b[j].is_ascii_whitespace() {
                j += 1;
            }
            if j < b.len() && b[j] == b'(' {
                let (mut depth, mut quoted) = (0usize, false);
                while j < b.len() {
                    match b[j] {
                        b'"' if j == 0 || b[j - 1] != b'\\' => quoted = !quoted,
                        b'(' if !quoted => depth += 1,
                        b')' if !quoted => {
                            depth -= 1;
                            if depth == 0 {
                                j += 1;
                                break;
                            }
                        }
                        _ => {}
                    }
                    j += 1;
                }
                i = j;
            }
            continue;
        }
        out.push(b[i] as char);
        i += 1;
    }
    out
}

/// Why a schema is not the layout expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchemaError {
    #[error("schema encoding {0:?}: expected ros2msg or ros2idl")]
    Encoding(String),
    #[error("schema text is not UTF-8")]
    NotUtf8,
    #[error("schema has no definition of {0}")]
    Missing(String),
    #[error("schema of {ty} does not match: {detail}")]
    Fields { ty: String, detail: String },
}

/// Checks that the schema `text` (in `encoding`) defines `ty` with the fields this crate decodes.
/// Dependencies defined in the schema are checked too, where this crate knows them.
pub fn check(ty: MsgType, encoding: &str, text: &[u8]) -> Result<(), SchemaError> {
    let text = std::str::from_utf8(text).map_err(|_| SchemaError::NotUtf8)?;
    let short = ty.short();
    match encoding {
        "ros2msg" => {
            let sections = msg_sections(text);
            let mut todo = vec![short.clone()];
            let mut done: Vec<String> = Vec::new();
            while let Some(t) = todo.pop() {
                if done.contains(&t) {
                    continue;
                }
                let pkg = t.split('/').next().unwrap_or_default().to_string();
                let given = if t == short {
                    sections.first().map(|s| s.1.as_str())
                } else {
                    sections.iter().find(|s| s.0 == t).map(|s| s.1.as_str())
                };
                done.push(t.clone());
                // A dependency the schema leaves out is not checked (the top level always is).
                let (Some(given), Some(ours)) = (given, text_of(&t)) else {
                    if t == short {
                        return Err(SchemaError::Missing(t));
                    }
                    continue;
                };
                let ours = parse_msg_fields(ours, &pkg);
                compare(&t, &parse_msg_fields(given, &pkg), &ours)?;
                todo.extend(
                    ours.into_iter()
                        .filter(|f| !is_primitive(&f.base))
                        .map(|f| f.base),
                );
            }
            Ok(())
        }
        "ros2idl" => {
            let name = short.rsplit('/').next().unwrap_or_default();
            let given =
                parse_idl_struct(text, name).ok_or_else(|| SchemaError::Missing(short.clone()))?;
            let pkg = short.split('/').next().unwrap_or_default();
            compare(
                &short,
                &given,
                &parse_msg_fields(text_of(&short).unwrap_or_default(), pkg),
            )
        }
        other => Err(SchemaError::Encoding(other.into())),
    }
}

fn compare(ty: &str, given: &[Field], ours: &[Field]) -> Result<(), SchemaError> {
    let bad = |detail: String| SchemaError::Fields {
        ty: ty.to_string(),
        detail,
    };
    for (i, o) in ours.iter().enumerate() {
        match given.get(i) {
            None => return Err(bad(format!("field {} ({o}) is missing", i + 1))),
            Some(g) if g != o => {
                return Err(bad(format!("field {} is `{g}`, expected `{o}`", i + 1)));
            }
            Some(_) => {}
        }
    }
    if given.len() > ours.len() {
        return Err(bad(format!(
            "{} fields, expected {}: `{}` is extra",
            given.len(),
            ours.len(),
            given[ours.len()]
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn definitions_carry_every_dependency_once_after_separators() {
        let d = MsgType::MarkerArray.definition();
        assert!(d.starts_with("Marker[] markers\n"));
        assert_eq!(d.matches("MSG: visualization_msgs/Marker\n").count(), 1);
        assert_eq!(d.matches("MSG: std_msgs/ColorRGBA\n").count(), 1);
        assert_eq!(d.matches("MSG: builtin_interfaces/Time\n").count(), 1);
        for line in d.lines().filter(|l| l.starts_with('=')) {
            assert_eq!(line, SEPARATOR);
        }
        assert!(d.contains("MSG: sensor_msgs/CompressedImage\n"));
        // Every type this crate writes has a definition it accepts.
        for ty in [
            MsgType::Image,
            MsgType::CameraInfo,
            MsgType::PointCloud2,
            MsgType::TransformStamped,
            MsgType::TfMessage,
            MsgType::Detection3DArray,
            MsgType::MarkerArray,
            MsgType::ImageAnnotations,
            MsgType::GroundPlane,
            MsgType::Calibration,
            MsgType::FrameLatency,
        ] {
            check(ty, "ros2msg", ty.definition().as_bytes())
                .unwrap_or_else(|e| panic!("{}: {e}", ty.name()));
        }
    }

    #[test]
    fn both_dependency_spellings_and_comments_are_accepted() {
        let schema = "# This message contains an uncompressed image\n\
            std_msgs/msg/Header header # Header timestamp\n\
            uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n\
            ================================================================================\n\
            MSG: std_msgs/msg/Header\nbuiltin_interfaces/msg/Time stamp\nstring frame_id\n\
            ================================================================================\n\
            MSG: builtin_interfaces/msg/Time\nint32 sec\nuint32 nanosec\n";
        check(MsgType::Image, "ros2msg", schema.as_bytes()).expect("pkg/msg/Type");
        let short = schema.replace("/msg/", "/");
        check(MsgType::Image, "ros2msg", short.as_bytes()).expect("pkg/Type");
        assert!(MsgType::Image.is_named("sensor_msgs/Image"));
        assert!(MsgType::Image.is_named("sensor_msgs/msg/Image"));
        assert!(!MsgType::Image.is_named("sensor_msgs/msg/CompressedImage"));
    }

    #[test]
    fn a_schema_that_only_claims_the_name_is_refused_with_the_field() {
        let compressed = text_of("sensor_msgs/CompressedImage").expect("text");
        let e = check(MsgType::Image, "ros2msg", compressed.as_bytes()).expect_err("wrong layout");
        assert!(e.to_string().contains("field 2"), "{e}");
        let bad_header = MsgType::Image
            .definition()
            .replace("int32 sec\nuint32 nanosec", "uint64 nanoseconds");
        let e = check(MsgType::Image, "ros2msg", bad_header.as_bytes()).expect_err("dependency");
        assert!(e.to_string().contains("builtin_interfaces/Time"), "{e}");
        assert!(matches!(
            check(MsgType::Image, "jsonschema", b"{}"),
            Err(SchemaError::Encoding(_))
        ));
    }

    #[test]
    fn idl_schemas_are_parsed_with_typedefs_and_annotations() {
        let idl = "================================================================================\n\
            IDL: sensor_msgs/msg/CameraInfo\n\
            #include \"std_msgs/msg/Header.idl\"\n\
            module sensor_msgs {\n  module msg {\n\
            typedef double double__9[9];\n    typedef double double__12[12];\n\
            @verbatim (language=\"comment\", text=\n  \"Meta information (with; a semicolon).\")\n\
            struct CameraInfo {\n      std_msgs::msg::Header header;\n      uint32 height;\n      uint32 width;\n\
            string distortion_model;\n      sequence<double> d;\n      double__9 k;\n      double__9 r;\n\
            double__12 p;\n      uint32 binning_x;\n      uint32 binning_y;\n\
            sensor_msgs::msg::RegionOfInterest roi;\n    };\n  };\n};\n";
        check(MsgType::CameraInfo, "ros2idl", idl.as_bytes()).expect("idl");
        let bad = idl.replace("double__12 p;", "double__9 p;");
        assert!(check(MsgType::CameraInfo, "ros2idl", bad.as_bytes()).is_err());
    }
}
