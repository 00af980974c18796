//! The model contract (`services/scoring/MODEL_CONTRACT.md`), checked when a session is built.

use ort::session::Session;
use ort::value::{TensorElementType, ValueType};

/// The contract version a model must declare in `prop3d.contract`.
pub const CONTRACT: &str = "prop3d-scoring-v1";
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
    if contract != CONTRACT {
        return Err(ContractError::BadMetadata {
            key: "prop3d.contract",
            value: contract,
            expected: "prop3d-scoring-v1",
        });
    }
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

    let needed: &[(&str, usize)] = match channels {
        Channels::Rgb => &INPUTS[..3],
        Channels::RgbHha => &INPUTS[..],
    };
    for &(name, rank) in needed {
        let Some(input) = session.inputs().iter().find(|i| i.name() == name) else {
            return Err(ContractError::MissingInput {
                name,
                channels: channels.as_str(),
                needed: match channels {
                    Channels::Rgb => "image, rois, context_rois",
                    Channels::RgbHha => "image, rois, context_rois, disparity, camera, plane",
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
    for &(name, tail) in &OUTPUTS {
        let Some(output) = session.outputs().iter().find(|o| o.name() == name) else {
            return Err(ContractError::MissingOutput { name });
        };
        check_tensor("output", name, output.dtype(), 1 + tail.len(), tail)?;
    }
    Ok(ModelInfo {
        channels,
        version,
        train_scale,
    })
}

/// Where each contract input sits in the session's input list (after [`check`] passed): the index of
/// image, rois, context_rois, then disparity, camera, plane (0 for the last three of an `rgb` model).
pub fn input_order(session: &Session, channels: Channels) -> Result<[usize; 6], ContractError> {
    let n = match channels {
        Channels::Rgb => 3,
        Channels::RgbHha => 6,
    };
    let mut order = [0usize; 6];
    for (k, (name, _)) in INPUTS.iter().enumerate().take(n) {
        order[k] = session
            .inputs()
            .iter()
            .position(|i| i.name() == *name)
            .ok_or(ContractError::MissingInput {
                name,
                channels: channels.as_str(),
                needed: "the contract's inputs",
            })?;
    }
    if session.inputs().len() != n {
        return Err(ContractError::BadTensor {
            kind: "model",
            name: "inputs".into(),
            reason: format!("has {} inputs, expected {n}", session.inputs().len()),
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
