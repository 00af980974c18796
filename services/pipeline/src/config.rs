//! The stage sections of a pipeline TOML, as the daemons read them.

use std::path::Path;

use anyhow::Context;
use prop3d_config::ConfigFile;
use prop3d_depth::config::DepthConfig;
use prop3d_ground::daemon::GroundSection;
use prop3d_proposals::daemon::ProposalsSection;
use prop3d_scoring::daemon::ScoringSection;

/// `[depth]`, `[ground]`, `[proposals]` and `[scoring]` of a pipeline file. The defaults are the code's,
/// which is what `deploy/config/default.toml` has for the first three (its `[depth]` is empty; it has
/// no `[ground]` or `[proposals]`); its `[scoring]` names the shipped RGB model and the demo's
/// `upscale` / `top_n`, which the commands take from their own flags instead.
#[derive(Debug, Clone, Default)]
pub struct Sections {
    pub depth: DepthConfig,
    pub ground: GroundSection,
    pub proposals: ProposalsSection,
    pub scoring: ScoringSection,
}

impl Sections {
    /// The sections of the pipeline file `path`, or the defaults. Relative paths in them (`[ground]
    /// model`, `[proposals] model_dir`, `[scoring] model`, `ort_library`) are relative to the file, as
    /// `prop3d run` makes `[scoring]`'s.
    pub fn load(path: Option<&Path>) -> anyhow::Result<Self> {
        match path {
            None => Ok(Self::default()),
            Some(p) => {
                let file = ConfigFile::read(p)?;
                let base = p.parent().unwrap_or(Path::new(""));
                Self::from_file(&file, Some(base))
                    .with_context(|| format!("pipeline config {}", p.display()))
            }
        }
    }

    /// The sections of a parsed file; `base` resolves relative paths (none: as they are).
    pub fn from_file(file: &ConfigFile, base: Option<&Path>) -> anyhow::Result<Self> {
        let mut s = Self {
            depth: file.section("depth")?,
            ground: file.section("ground")?,
            proposals: file.section("proposals")?,
            scoring: file.section("scoring")?,
        };
        s.depth.sgm.validate().context("[depth] sgm")?;
        if let Some(base) = base {
            let abs = |p: &mut Option<std::path::PathBuf>| {
                if let Some(v) = p.as_mut()
                    && v.is_relative()
                {
                    *v = base.join(&*v);
                }
            };
            abs(&mut s.ground.model);
            abs(&mut s.proposals.model_dir);
            abs(&mut s.scoring.model);
            abs(&mut s.scoring.ort_library);
        }
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_stage_sections_and_names_unknown_keys() {
        let p = Path::new("/x/pipeline.toml");
        let f = ConfigFile::parse(
            p,
            "[depth.sgm]\np1 = 8\n[ground]\nmodel = \"m.json\"\n[proposals]\nk = 10\n",
        )
        .expect("parses");
        let s = Sections::from_file(&f, Some(Path::new("/x"))).expect("valid");
        assert_eq!(s.depth.sgm.p1, 8);
        assert_eq!(s.proposals.k, 10);
        assert_eq!(s.ground.model.as_deref(), Some(Path::new("/x/m.json")));
        let f = ConfigFile::parse(p, "[depth.cloud]\nmax_depth = 3.0\n").expect("parses");
        let e = Sections::from_file(&f, None).expect_err("unknown key");
        assert!(format!("{e:#}").contains("max_depth"), "{e:#}");
    }

    #[test]
    fn the_default_config_file_gives_the_default_stage_sections() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/config/default.toml");
        let s = Sections::load(Some(&path)).expect("deploy/config/default.toml");
        let d = Sections::default();
        assert_eq!(s.depth, d.depth);
        assert_eq!(s.ground, d.ground);
        assert_eq!(s.proposals, d.proposals);
    }
}
