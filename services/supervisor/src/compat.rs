//! Whether a config can serve the pipeline it runs in: a stage whose own input mode differs from the
//! pipeline's would wait for a topic nobody publishes. Checked by `prop3d run` before any process starts
//! (the file against its own `[pipeline]`) and by `prop3d swap STAGE --config F` before the new process
//! starts (F against the running pipeline).
//!
//! Of the stage sections only `[depth]` has a `mode` key; ground, proposals, scoring, source and sink take
//! the `[pipeline] mode` of their file. The depth stage's effective mode is its file's `[depth] mode`, else
//! that file's `[pipeline] mode` (at a swap: the new file's, which may differ from the running pipeline's).
//!
//! What the source publishes, by the pipeline's mode:
//!
//! | pipeline | stereo pairs | LIDAR scans | left image alone                 |
//! |----------|--------------|-------------|----------------------------------|
//! | stereo   | yes          | no          | (in the pairs)                   |
//! | lidar    | no           | yes         | when the pipeline has `scoring`  |
//! | hybrid   | yes          | yes         | (in the pairs)                   |
//!
//! What the depth stage needs, by its effective mode: stereo: stereo pairs; lidar: LIDAR scans, plus the
//! left image (a pair or the left image alone) when its file's `[pipeline] stages` has `scoring`, to carry
//! it on to that stage; hybrid: stereo pairs and LIDAR scans. Hence:
//!
//! | `[depth] mode` | stereo pipeline   | lidar pipeline      | hybrid pipeline               |
//! |----------------|-------------------|---------------------|-------------------------------|
//! | stereo         | yes               | no: no stereo pairs | yes (ignores the LIDAR scans) |
//! | lidar          | no: no LIDAR scans| yes                 | yes (ignores the right image) |
//! | hybrid         | no: no LIDAR scans| no: no stereo pairs | yes                           |
//!
//! In a lidar pipeline, a LIDAR depth stage also needs the left image exactly when the pipeline has a
//! scoring stage: with `scoring` in its file but not in the running pipeline it would wait for an image the
//! source does not publish; without it but with scoring running, it would not carry the image the scoring
//! stage needs. (Only a swap can get there: at start the file is the pipeline.)

use anyhow::bail;
use prop3d_config::{ConfigFile, InputMode, PipelineSection};
use prop3d_depth::config::{DepthConfig, Mode};

/// The topics the source of a pipeline publishes.
#[derive(Debug, Clone, Copy)]
struct Published {
    pairs: bool,
    scans: bool,
    /// A left image, in a pair or alone.
    left_image: bool,
}

fn published(pipeline: &PipelineSection) -> Published {
    let scoring = has_scoring(pipeline);
    match pipeline.mode {
        InputMode::Stereo => Published {
            pairs: true,
            scans: false,
            left_image: true,
        },
        InputMode::Lidar => Published {
            pairs: false,
            scans: true,
            left_image: scoring,
        },
        InputMode::Hybrid => Published {
            pairs: true,
            scans: true,
            left_image: true,
        },
    }
}

fn has_scoring(pipeline: &PipelineSection) -> bool {
    pipeline.stages.iter().any(|s| s == "scoring")
}

fn input_name(m: InputMode) -> &'static str {
    match m {
        InputMode::Stereo => "stereo",
        InputMode::Lidar => "lidar",
        InputMode::Hybrid => "hybrid",
    }
}

fn depth_name(m: Mode) -> &'static str {
    match m {
        Mode::Stereo => "stereo",
        Mode::Lidar => "lidar",
        Mode::Hybrid => "hybrid",
    }
}

/// Checks every stage of `pipeline` that `file` configures (`prop3d run`: the file is the pipeline's own).
pub fn check(file: &ConfigFile, pipeline: &PipelineSection) -> anyhow::Result<()> {
    for stage in &pipeline.stages {
        check_stage(file, pipeline, stage)?;
    }
    Ok(())
}

/// Checks that a process of `stage` reading `file` can serve the running `pipeline` (`prop3d swap`).
pub fn check_stage(
    file: &ConfigFile,
    pipeline: &PipelineSection,
    stage: &str,
) -> anyhow::Result<()> {
    match stage {
        "depth" => check_depth(file, pipeline),
        // No other stage section has a mode of its own.
        _ => Ok(()),
    }
}

fn check_depth(file: &ConfigFile, pipeline: &PipelineSection) -> anyhow::Result<()> {
    let cfg: DepthConfig = file.section("depth")?;
    let own: PipelineSection = file.section("pipeline")?;
    let mode = cfg.mode.unwrap_or(own.mode);
    // Names where the mode came from, as the user wrote it (or did not).
    let what = match cfg.mode {
        Some(m) => format!("[depth] mode = {:?}", depth_name(m)),
        None => format!(
            "[depth] mode (unset: the [pipeline] mode of this file, {:?})",
            input_name(own.mode)
        ),
    };
    let pipe = input_name(pipeline.mode);
    let path = file.path().display();
    let has = published(pipeline);
    let missing = match mode {
        Mode::Stereo | Mode::Hybrid if !has.pairs => Some("stereo pairs"),
        Mode::Lidar | Mode::Hybrid if !has.scans => Some("LIDAR scans"),
        _ => None,
    };
    if let Some(topic) = missing {
        bail!("{path}: {what} cannot serve a {pipe:?} pipeline (the source publishes no {topic})");
    }
    if mode == Mode::Lidar {
        let carries = has_scoring(&own);
        if carries && !has.left_image {
            bail!(
                "{path}: {what} with \"scoring\" in [pipeline] stages cannot serve a {pipe:?} pipeline \
                 without a scoring stage (the source publishes no left image to carry on)"
            );
        }
        if !carries && has_scoring(pipeline) {
            bail!(
                "{path}: {what} without \"scoring\" in [pipeline] stages cannot serve a {pipe:?} \
                 pipeline with a scoring stage (it would not carry on the left image that stage needs)"
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    fn pipeline(mode: InputMode, stages: &[&str]) -> PipelineSection {
        PipelineSection {
            mode,
            stages: stages.iter().map(|s| s.to_string()).collect(),
            ..PipelineSection::default()
        }
    }

    fn file(text: &str) -> ConfigFile {
        ConfigFile::parse(Path::new("f.toml"), text).expect("parse")
    }

    const SMALL: &[&str] = &["source", "depth", "sink"];
    const FULL: &[&str] = &["source", "depth", "ground", "proposals", "scoring", "sink"];

    #[test]
    fn the_table_of_depth_modes_against_pipeline_modes() {
        use InputMode::{Hybrid, Lidar, Stereo};
        // (depth mode, pipeline mode, fits)
        let table = [
            ("stereo", Stereo, true),
            ("stereo", Lidar, false),
            ("stereo", Hybrid, true),
            ("lidar", Stereo, false),
            ("lidar", Lidar, true),
            ("lidar", Hybrid, true),
            ("hybrid", Stereo, false),
            ("hybrid", Lidar, false),
            ("hybrid", Hybrid, true),
        ];
        for (depth, mode, fits) in table {
            let p = pipeline(mode, SMALL);
            let f = file(&format!(
                "[pipeline]\nmode = {:?}\nstages = [\"source\", \"depth\", \"sink\"]\n\
                 [depth]\nmode = {depth:?}\n",
                input_name(mode)
            ));
            let r = check(&f, &p);
            assert_eq!(r.is_ok(), fits, "{depth} in {mode:?}: {r:?}");
            if let Err(e) = r {
                let e = e.to_string();
                assert!(
                    e.starts_with("f.toml: [depth] mode = ")
                        && e.contains(&format!("{depth:?}"))
                        && e.contains(&format!("{:?} pipeline", input_name(mode))),
                    "{e}"
                );
            }
        }
    }

    #[test]
    fn the_start_error_names_file_section_key_both_modes_and_the_missing_topic() {
        let p = pipeline(InputMode::Stereo, SMALL);
        let e = check(&file("[depth]\nmode = \"lidar\"\n"), &p)
            .expect_err("lidar depth in a stereo pipeline")
            .to_string();
        assert_eq!(
            e,
            "f.toml: [depth] mode = \"lidar\" cannot serve a \"stereo\" pipeline \
             (the source publishes no LIDAR scans)"
        );
    }

    #[test]
    fn a_swap_file_without_a_depth_mode_takes_its_own_pipeline_mode() {
        // No [pipeline]: the new process would run in the default (stereo) mode.
        let p = pipeline(InputMode::Lidar, SMALL);
        let e = check_stage(&file("[depth]\nwidth = 1242\n"), &p, "depth")
            .expect_err("stereo depth in a lidar pipeline")
            .to_string();
        assert!(
            e.contains("[depth] mode (unset") && e.contains("no stereo pairs"),
            "{e}"
        );
        // Other stages have no mode of their own.
        check_stage(&file("[depth]\nmode = \"hybrid\"\n"), &p, "sink").expect("sink");
        // A file without modes is the default stereo pipeline's.
        check(&ConfigFile::empty(), &pipeline(InputMode::Stereo, SMALL)).expect("default");
    }

    #[test]
    fn lidar_depth_needs_the_left_image_exactly_when_the_pipeline_scores() {
        let full = "[pipeline]\nmode = \"lidar\"\n\
                    stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n";
        let small = "[pipeline]\nmode = \"lidar\"\nstages = [\"source\", \"depth\", \"sink\"]\n";
        check(&file(full), &pipeline(InputMode::Lidar, FULL)).expect("full");
        check(&file(small), &pipeline(InputMode::Lidar, SMALL)).expect("small");
        let e = check_stage(&file(full), &pipeline(InputMode::Lidar, SMALL), "depth")
            .expect_err("waits for an image")
            .to_string();
        assert!(e.contains("no left image"), "{e}");
        let e = check_stage(&file(small), &pipeline(InputMode::Lidar, FULL), "depth")
            .expect_err("starves scoring")
            .to_string();
        assert!(e.contains("would not carry on the left image"), "{e}");
        // A hybrid pipeline publishes pairs, which carry the left image.
        let hybrid_full = full.replace("\"lidar\"", "\"hybrid\"") + "[depth]\nmode = \"lidar\"\n";
        check(&file(&hybrid_full), &pipeline(InputMode::Hybrid, FULL)).expect("hybrid");
    }

    #[test]
    fn the_shipped_configs_fit_their_pipelines() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/config");
        for e in std::fs::read_dir(&dir).expect("deploy/config") {
            let path = e.expect("entry").path();
            if path.extension().is_some_and(|x| x == "toml") {
                let f = ConfigFile::read(&path).expect("read");
                let p: PipelineSection = f.section("pipeline").expect("pipeline");
                check(&f, &p).unwrap_or_else(|e| panic!("{e:#}"));
            }
        }
    }
}
