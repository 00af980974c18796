//! The model contract (`services/scoring/MODEL_CONTRACT.md`), checked when a session is built.

use ort::session::Session;
use ort::value::{TensorElementType, ValueType};

use crate::roi_align::RoiAlignSpec;

/// The contract version a model must declare in `prop3d.contract`.
pub const CONTRACT: &str = "prop3d-scoring-v1";
/// The backbone of a split model (`MODEL_CONTRACT.md`, "Split models"): the image inputs, one output
/// `features`; its metadata names the head file and the RoIAlign the stage applies between the two.
pub const CONTRACT_BACKBONE: &str = "prop3d-scoring-v1-backbone";
/// The head of a split model: `pooled` and `context_pooled` in, the three contract outputs out.
pub const CONTRACT_HEAD: &str = "prop3d-scoring-v1-head";
/// The class order of `cls_prob` (`prop3d.classes`).
pub const CLASSES: &str = "background,Car,Pedestrian,Cyclist";
/// Background plus the three KITTI classes.
pub const N_CLASSES: usize = 4;
/// tx, ty, tz, th, tw, tl.
pub const N_DELTAS: usize = 6;

/// Which image channels the model reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channels {
    /// The left image.
    Rgb,
    /// The left image plus disparity, camera and plane, from which the model computes HHA.
    RgbHha,
}

impl Channels {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Rgb => "rgb",
            Self::RgbHha => "rgb-hha",
        }
    }
}

/// What the stage learned about a model from its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub channels: Channels,
    pub version: String,
    pub train_scale: Option<f32>,
    /// A split model's head and pooling; `None` for a model with RoIAlign in its graph.
    pub split: Option<SplitInfo>,
}

/// The backbone's description of its head (`prop3d.head`, `prop3d.head_sha256`, `prop3d.roi_align`).
#[derive(Debug, Clone, PartialEq)]
pub struct SplitInfo {
    /// The head's file name, in the backbone's directory.
    pub head: String,
    /// Lower-case hex sha256 of the head file: a backbone only runs with the head it was split with.
    pub head_sha256: String,
    pub roi_align: RoiAlignSpec,
}

/// Why a model was refused. Each names the input, output or metadata key at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContractError {
    #[error("metadata key `{key}` is missing")]
    MissingMetadata { key: &'static str },
    #[error("metadata key `{key}` = {value:?}, expected {expected}")]
    BadMetadata {
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("input `{name}` is missing (a `{channels}` model needs {needed})")]
    MissingInput {
        name: &'static str,
        channels: &'static str,
        needed: &'static str,
    },
    #[error("input `{name}` is not part of the contract")]
    UnknownInput { name: String },
    #[error("output `{name}` is missing (needed: cls_prob, box_deltas, orientation)")]
    MissingOutput { name: &'static str },
    #[error("{kind} `{name}`: {reason}")]
    BadTensor {
        kind: &'static str,
        name: String,
        reason: String,
    },
}

/// Input name and rank: the first three are every model's, the last three only `rgb-hha` models'.
const INPUTS: [(&str, usize); 6] = [
    ("image", 4),
    ("rois", 2),
    ("context_rois", 2),
    ("disparity", 4),
    ("camera", 1),
    ("plane", 1),
];
/// A split model's backbone inputs: the image, and for `rgb-hha` the three HHA inputs.
const BACKBONE_INPUTS: [(&str, usize); 4] =
    [("image", 4), ("disparity", 4), ("camera", 1), ("plane", 1)];
/// Output name, rank, and the fixed trailing dimensions.
const OUTPUTS: [(&str, &[i64]); 3] = [
    ("cls_prob", &[N_CLASSES as i64]),
    ("box_deltas", &[N_CLASSES as i64, N_DELTAS as i64]),
    ("orientation", &[N_CLASSES as i64, 2]),
];

/// Checks a session against the contract.
pub fn check(session: &Session) -> Result<ModelInfo, ContractError> {
    let meta = session.metadata().map_err(|e| ContractError::BadMetadata {
        key: "prop3d.contract",
        value: format!("unreadable: {e}"),
        expected: "readable model metadata",
    })?;
    let get = |key: &'static str| meta.custom(key);
    let contract = get("prop3d.contract").ok_or(ContractError::MissingMetadata {
        key: "prop3d.contract",
    })?;
    let split = match contract.as_str() {
        CONTRACT => false,
        CONTRACT_BACKBONE => true,
        CONTRACT_HEAD => {
            return Err(ContractError::BadMetadata {
                key: "prop3d.contract",
                value: contract,
                expected: "prop3d-scoring-v1 or prop3d-scoring-v1-backbone (this file is the head of \
                           a split model: load its backbone, which names it)",
            });
        }
        _ => {
            return Err(ContractError::BadMetadata {
                key: "prop3d.contract",
                value: contract,
                expected: "prop3d-scoring-v1 or prop3d-scoring-v1-backbone",
            });
        }
    };
    let classes = get("prop3d.classes").ok_or(ContractError::MissingMetadata {
        key: "prop3d.classes",
    })?;
    if classes.replace(' ', "") != CLASSES {
        return Err(ContractError::BadMetadata {
            key: "prop3d.classes",
            value: classes,
            expected: "background,Car,Pedestrian,Cyclist",
        });
    }
    let channels = match get("prop3d.channels").as_deref() {
        Some("rgb") => Channels::Rgb,
        Some("rgb-hha") => Channels::RgbHha,
        Some(other) => {
            return Err(ContractError::BadMetadata {
                key: "prop3d.channels",
                value: other.to_string(),
                expected: "rgb or rgb-hha",
            });
        }
        None => {
            return Err(ContractError::MissingMetadata {
                key: "prop3d.channels",
            });
        }
    };
    let train_scale = get("prop3d.train_scale").and_then(|s| s.trim().parse().ok());
    let version = get("prop3d.version").unwrap_or_default();

    let needed = needed_inputs(channels, split);
    for &(name, rank) in needed {
        let Some(input) = session.inputs().iter().find(|i| i.name() == name) else {
            return Err(ContractError::MissingInput {
                name,
                channels: channels.as_str(),
                needed: match (channels, split) {
                    (Channels::Rgb, false) => "image, rois, context_rois",
                    (Channels::RgbHha, false) => {
                        "image, rois, context_rois, disparity, camera, plane"
                    }
                    (Channels::Rgb, true) => "image (a backbone)",
                    (Channels::RgbHha, true) => "image, disparity, camera, plane (a backbone)",
                },
            });
        };
        check_tensor("input", name, input.dtype(), rank, &[])?;
    }
    if let Some(extra) = session
        .inputs()
        .iter()
        .find(|i| !needed.iter().any(|(n, _)| *n == i.name()))
    {
        return Err(ContractError::UnknownInput {
            name: extra.name().to_string(),
        });
    }
    // The image has 3 channels in either variant (HHA is computed inside the graph).
    if let Some(i) = session.inputs().iter().find(|i| i.name() == "image")
        && let ValueType::Tensor { shape, .. } = i.dtype()
        && shape.len() == 4
        && shape[1] != 3
        && shape[1] != -1
    {
        return Err(ContractError::BadTensor {
            kind: "input",
            name: "image".into(),
            reason: format!("has {} channels, expected 3 (RGB in [0, 1])", shape[1]),
        });
    }
    let split = if split {
        let Some(output) = session.outputs().iter().find(|o| o.name() == "features") else {
            return Err(ContractError::MissingOutput { name: "features" });
        };
        check_tensor("output", "features", output.dtype(), 4, &[])?;
        let head =
            get("prop3d.head").ok_or(ContractError::MissingMetadata { key: "prop3d.head" })?;
        if head.is_empty()
            || head.contains(['/', '\\'])
            || head.starts_with('.')
            || !head.ends_with(".onnx")
        {
            return Err(ContractError::BadMetadata {
                key: "prop3d.head",
                value: head,
                expected: "a file name beside the backbone, ending in .onnx",
            });
        }
        let sha = get("prop3d.head_sha256").ok_or(ContractError::MissingMetadata {
            key: "prop3d.head_sha256",
        })?;
        if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(ContractError::BadMetadata {
                key: "prop3d.head_sha256",
                value: sha,
                expected: "64 hex digits",
            });
        }
        let spec = get("prop3d.roi_align").ok_or(ContractError::MissingMetadata {
            key: "prop3d.roi_align",
        })?;
        let roi_align = RoiAlignSpec::parse(&spec).map_err(|_| ContractError::BadMetadata {
            key: "prop3d.roi_align",
            value: spec,
            expected: "output_h,output_w,spatial_scale,sampling_ratio,avg",
        })?;
        Some(SplitInfo {
            head,
            head_sha256: sha.to_ascii_lowercase(),
            roi_align,
        })
    } else {
        check_outputs(session)?;
        None
    };
    Ok(ModelInfo {
        channels,
        version,
        train_scale,
        split,
    })
}

fn needed_inputs(channels: Channels, split: bool) -> &'static [(&'static str, usize)] {
    match (channels, split) {
        (Channels::Rgb, false) => &INPUTS[..3],
        (Channels::RgbHha, false) => &INPUTS[..],
        (Channels::Rgb, true) => &BACKBONE_INPUTS[..1],
        (Channels::RgbHha, true) => &BACKBONE_INPUTS[..],
    }
}

fn check_outputs(session: &Session) -> Result<(), ContractError> {
    for &(name, tail) in &OUTPUTS {
        let Some(output) = session.outputs().iter().find(|o| o.name() == name) else {
            return Err(ContractError::MissingOutput { name });
        };
        check_tensor("output", name, output.dtype(), 1 + tail.len(), tail)?;
    }
    Ok(())
}

/// Checks the head of a split model: its contract, `pooled` and `context_pooled` (rank 4, nothing
/// else) and the three outputs. Returns the positions of `pooled` and `context_pooled` in its inputs.
pub fn check_head(session: &Session) -> Result<[usize; 2], ContractError> {
    let meta = session.metadata().map_err(|e| ContractError::BadMetadata {
        key: "prop3d.contract",
        value: format!("unreadable: {e}"),
        expected: "readable model metadata",
    })?;
    match meta.custom("prop3d.contract") {
        Some(c) if c == CONTRACT_HEAD => {}
        Some(c) => {
            return Err(ContractError::BadMetadata {
                key: "prop3d.contract",
                value: c,
                expected: "prop3d-scoring-v1-head",
            });
        }
        None => {
            return Err(ContractError::MissingMetadata {
                key: "prop3d.contract",
            });
        }
    }
    let mut order = [0usize; 2];
    for (k, name) in ["pooled", "context_pooled"].into_iter().enumerate() {
        let Some(pos) = session.inputs().iter().position(|i| i.name() == name) else {
            return Err(ContractError::MissingInput {
                name,
                channels: "head",
                needed: "pooled, context_pooled",
            });
        };
        check_tensor("input", name, session.inputs()[pos].dtype(), 4, &[])?;
        order[k] = pos;
    }
    if let Some(extra) = session
        .inputs()
        .iter()
        .find(|i| i.name() != "pooled" && i.name() != "context_pooled")
    {
        return Err(ContractError::UnknownInput {
            name: extra.name().to_string(),
        });
    }
    check_outputs(session)?;
    Ok(order)
}

/// Where each contract input sits in the session's input list (after [`check`] passed): the index of
/// image, rois, context_rois, then disparity, camera, plane. Inputs the model does not have (the last
/// three of an `rgb` model, the boxes of a split model's backbone) get `usize::MAX`.
pub fn input_order(session: &Session, info: &ModelInfo) -> Result<[usize; 6], ContractError> {
    let needed = needed_inputs(info.channels, info.split.is_some());
    let mut order = [usize::MAX; 6];
    for (k, (name, _)) in INPUTS.iter().enumerate() {
        if !needed.iter().any(|(n, _)| n == name) {
            continue;
        }
        order[k] = session
            .inputs()
            .iter()
            .position(|i| i.name() == *name)
            .ok_or(ContractError::MissingInput {
                name,
                channels: info.channels.as_str(),
                needed: "the contract's inputs",
            })?;
    }
    if session.inputs().len() != needed.len() {
        return Err(ContractError::BadTensor {
            kind: "model",
            name: "inputs".into(),
            reason: format!(
                "has {} inputs, expected {}",
                session.inputs().len(),
                needed.len()
            ),
        });
    }
    Ok(order)
}

fn check_tensor(
    kind: &'static str,
    name: &str,
    ty: &ValueType,
    rank: usize,
    tail: &[i64],
) -> Result<(), ContractError> {
    let bad = |reason: String| ContractError::BadTensor {
        kind,
        name: name.to_string(),
        reason,
    };
    let ValueType::Tensor { ty, shape, .. } = ty else {
        return Err(bad("is not a tensor".into()));
    };
    if *ty != TensorElementType::Float32 {
        return Err(bad(format!("has element type {ty:?}, expected float32")));
    }
    if shape.len() != rank {
        return Err(bad(format!(
            "has rank {} ({:?}), expected {rank}",
            shape.len(),
            &shape[..]
        )));
    }
    let off = rank - tail.len();
    for (k, &want) in tail.iter().enumerate() {
        let got = shape[off + k];
        if got != want && got != -1 {
            return Err(bad(format!(
                "dimension {} is {got}, expected {want} (shape {:?})",
                off + k,
                &shape[..]
            )));
        }
    }
    Ok(())
}
