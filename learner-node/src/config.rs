//! The learner's TOML configuration: serde defaults, unknown keys rejected,
//! errors that name the key and the file.

use anyhow::bail;
use serde::{Deserialize, Serialize};

/// Everything the learner can be configured with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// How to reach the control node.
    pub link: LinkSection,
    /// The two-host link (ROS 2): domain, namespace, interfaces.
    pub ros2: protocol::settings::Ros2Section,
    /// What one session does.
    pub session: SessionSection,
    /// Rounds, queries and their selection.
    pub rlhf: RlhfSection,
    /// Reconstruction backend.
    pub recon: ReconSection,
    /// Reward model.
    pub reward: crate::reward::RewardConfig,
    /// Policy optimisation (Table I defaults).
    pub ppo: crate::ppo::PpoConfig,
    /// Who answers the questions.
    pub operator: crate::operator::OperatorConfig,
    /// The final comparison of policies.
    pub evaluation: EvaluationSection,
    /// Optional networks from files the user supplies.
    pub models: ModelsSection,
    /// The operator's web page (`operator.kind = "web"`, `learner-node serve-ui`).
    pub ui: crate::web::UiConfig,
    /// Regions of interest: the scene's ground truth or the inspector's marks.
    pub roi: crate::roi::RoiConfig,
    /// The live Foxglove view (off unless `foxglove = true` or `--live`).
    pub live: crate::live::LiveConfig,
}

/// `[models]`: user-supplied ONNX files (nothing is downloaded).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsSection {
    /// LPIPS network taking (in0, in1) [1, 3, H, W] in [-1, 1]; LPIPS is N/A without it.
    pub lpips_onnx: Option<std::path::PathBuf>,
    /// CNN backbone for observations (e.g. YOLO11 exported by ultralytics); the weight-free extractor without it.
    pub features_onnx: Option<std::path::PathBuf>,
    /// Input size the backbone is run at, [width, height].
    pub features_input: [u32; 2],
    /// SAM / MobileSAM image encoder: one input (e.g. `images`) [1, 3, 1024, 1024], output
    /// `image_embeddings` [1, 256, 64, 64] (see `roi::sam`); needs `sam_decoder_onnx`
    /// too; the built-in click segmenter without it.
    pub sam_encoder_onnx: Option<std::path::PathBuf>,
    /// SAM / MobileSAM prompt decoder as exported by segment-anything's
    /// `scripts/export_onnx_model.py` (see `roi::sam`); needs `sam_encoder_onnx`
    /// too; the built-in click segmenter without it.
    pub sam_decoder_onnx: Option<std::path::PathBuf>,
}

impl ModelsSection {
    /// The SAM pair, where both files are given (one alone is refused at load).
    pub fn sam(&self) -> Option<crate::roi::SamFiles> {
        match (&self.sam_encoder_onnx, &self.sam_decoder_onnx) {
            (Some(e), Some(d)) => Some(crate::roi::SamFiles {
                encoder: e.clone(),
                decoder: d.clone(),
            }),
            _ => None,
        }
    }
}

impl Default for ModelsSection {
    fn default() -> Self {
        Self {
            lpips_onnx: None,
            features_onnx: None,
            features_input: [320, 256],
            sam_encoder_onnx: None,
            sam_decoder_onnx: None,
        }
    }
}

/// How pairs are chosen for the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum QuerySelection {
    /// Uniformly random pairs (the paper's).
    Random,
    /// Pairs the reward-model ensemble disagrees on most.
    Disagreement,
}

/// `[rlhf]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RlhfSection {
    /// Questions asked about the random exploration segments.
    pub initial_queries: u32,
    /// Online rounds after the first policy: policy trajectories on the arm, new questions.
    pub rounds: u32,
    /// Policy trajectories per online round.
    pub segments_per_round: u32,
    /// Questions per online round.
    pub queries_per_round: u32,
    /// How pairs are chosen in online rounds (the first questions are always random).
    pub query_selection: QuerySelection,
}

impl Default for RlhfSection {
    fn default() -> Self {
        Self {
            initial_queries: 24,
            rounds: 2,
            segments_per_round: 6,
            queries_per_round: 12,
            query_selection: QuerySelection::Disagreement,
        }
    }
}

/// `recon.backend`: which reconstruction a session fits.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The built-in voxel radiance field (CPU).
    Grid,
    /// The built-in 3D Gaussian splatting (CPU).
    Gaussians,
    /// A GPU trainer run by the commands of `[recon.external]`.
    External,
}

impl Backend {
    pub const ALL: [Backend; 3] = [Backend::Grid, Backend::Gaussians, Backend::External];

    /// The name the configuration and the reports use.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Grid => "grid",
            Backend::Gaussians => "gaussians",
            Backend::External => "external",
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Backend::ALL
            .into_iter()
            .find(|b| b.name() == s)
            .ok_or_else(|| {
                format!("no reconstruction backend {s:?}: the backends are \"grid\", \"gaussians\" and \"external\"")
            })
    }
}

/// `[recon]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ReconSection {
    /// `grid` (built-in voxel grid, CPU), `gaussians` (built-in 3D Gaussian
    /// splatting, CPU) or `external` (a GPU trainer through `[recon.external]`).
    pub backend: Backend,
    /// The built-in voxel grid's knobs.
    pub grid: crate::recon::grid::GridConfig,
    /// The built-in Gaussian splatting's knobs.
    pub gaussians: crate::recon::gaussians::GaussianConfig,
    /// Commands of the external trainer.
    pub external: Option<crate::recon::external::ExternalConfig>,
}

impl Default for ReconSection {
    fn default() -> Self {
        Self {
            backend: Backend::Grid,
            grid: Default::default(),
            gaussians: Default::default(),
            external: None,
        }
    }
}

impl ReconSection {
    /// The reconstruction backend this section names.
    pub fn backend(&self) -> std::sync::Arc<dyn crate::recon::Reconstructor> {
        match (self.backend, &self.external) {
            (Backend::External, Some(ext)) => {
                std::sync::Arc::new(crate::recon::external::ExternalReconstructor {
                    config: ext.clone(),
                })
            }
            (Backend::Gaussians, _) => {
                std::sync::Arc::new(crate::recon::gaussians::GaussianReconstructor {
                    config: self.gaussians.clone(),
                })
            }
            // `external` without its table is refused by `Config::validate`
            // (at load, and for each of a table's runs).
            (Backend::Grid | Backend::External, _) => {
                std::sync::Arc::new(crate::recon::grid::GridReconstructor {
                    config: self.grid.clone(),
                })
            }
        }
    }

    /// The quick reconstructions oracle-greedy searches with: the session's
    /// own kind of fit (Gaussians for `gaussians`, the grid otherwise: an
    /// external trainer is too slow to search with), `iterations` steps, on
    /// views at 1/`downsample` of their size.
    pub fn quick_backend(
        &self,
        downsample: u32,
        iterations: u32,
    ) -> std::sync::Arc<dyn crate::recon::Reconstructor> {
        let f = downsample.max(1);
        if self.backend == Backend::Gaussians {
            return std::sync::Arc::new(crate::recon::gaussians::GaussianReconstructor {
                config: self.gaussians.quick(f, iterations),
            });
        }
        std::sync::Arc::new(crate::recon::grid::GridReconstructor {
            config: crate::recon::grid::GridConfig {
                iterations,
                coarse_iterations: iterations / 3,
                // 1/f² of the rays: each step sees the same share of the views' pixels.
                batch_rays: (self.grid.batch_rays / (f * f)).max(512),
                ..self.grid.clone()
            },
        })
    }

    /// The kind of fit [`Self::quick_backend`] makes.
    pub fn quick_kind(&self) -> &'static str {
        if self.backend == Backend::Gaussians {
            "gaussians"
        } else {
            "grid"
        }
    }
}

/// `[evaluation]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluationSection {
    /// Trajectories per policy (N), every policy from the same N starts; the
    /// report's confidence intervals are over these starts (at least 2 for an interval).
    pub trajectories: u32,
    /// Oracle-greedy: candidates tried per step (each costs a quick reconstruction).
    pub oracle_candidates: u32,
    /// Oracle-greedy: iterations of the quick reconstructions it searches with.
    pub oracle_iterations: u32,
    /// Oracle-greedy: its quick reconstructions fit and are scored at
    /// 1/`quick_downsample` of the camera's resolution (the quick fidelity;
    /// segments, the operator's views and every reported score are at full).
    pub quick_downsample: u32,
    /// The ROI-aware next-best-view baseline's motion cost: the share of the
    /// ROI's cells one metre of path is worth (0.1: a 0.3 m move must resolve
    /// 3 % of the ROI anew to beat staying close).
    pub roi_nbv_cost_per_m: f64,
}

impl Default for EvaluationSection {
    fn default() -> Self {
        Self {
            trajectories: 16,
            oracle_candidates: 5,
            oracle_iterations: 60,
            quick_downsample: 2,
            roi_nbv_cost_per_m: 0.1,
        }
    }
}

/// `[link]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSection {
    /// `shm` (iceoryx2, one host) or `ros2` (two hosts on the lab LAN).
    pub transport: protocol::settings::TransportKind,
    /// iceoryx2 service prefix of the control node (ignored by `demo`, which picks its own).
    pub prefix: String,
    /// iceoryx2 domain: the prefix of every file iceoryx2 makes in /dev/shm
    /// and under /tmp/iceoryx2 ("" = iceoryx2's own, `iox2_`); the control
    /// node's `shm.domain`.
    pub domain: String,
    /// How long to wait for a control node to appear, seconds (a control
    /// node builds its viewpoint set before it serves: the restricted cell's
    /// took 31 s on a 2-core machine).
    pub connect_timeout_s: f64,
    /// Longest a single move-and-capture may take, seconds.
    pub move_timeout_s: f64,
    /// How long a session waits, paused, for a control node that has gone,
    /// or for the arm another learner holds, seconds.
    pub reconnect_timeout_s: f64,
    /// While it waits on the operator, a session renews its hold of the arm
    /// this often, seconds (a ping): keep it below the control node's
    /// `link.lease_s` (120 s), or another learner may take the arm meanwhile.
    pub lease_renewal_s: f64,
}

impl Default for LinkSection {
    fn default() -> Self {
        Self {
            transport: Default::default(),
            prefix: "prefview/default".into(),
            domain: String::new(),
            connect_timeout_s: 90.0,
            move_timeout_s: 60.0,
            reconnect_timeout_s: 300.0,
            lease_renewal_s: 30.0,
        }
    }
}

impl LinkSection {
    /// The iceoryx2 link's settings: this prefix and domain, iceoryx2's defaults otherwise.
    pub fn shm(&self) -> protocol::shm::ShmConfig {
        protocol::shm::ShmConfig::new(&self.prefix).with_domain(&self.domain)
    }
}

/// `[session]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SessionSection {
    /// Random exploration trajectories (segments).
    pub trajectories: u32,
    /// Viewpoints per trajectory: the paper's "photos taken per reconstruction" (k).
    pub steps: u32,
    /// Seed of everything random in the session.
    pub seed: u64,
    /// Write renders of every reconstruction at the evaluation viewpoints as PNG.
    pub save_images: bool,
}

impl Default for SessionSection {
    fn default() -> Self {
        Self {
            trajectories: 12,
            steps: 10,
            seed: 1,
            save_images: true,
        }
    }
}

impl startup::TomlConfig for Config {
    fn check(&self) -> anyhow::Result<()> {
        self.validate()
    }
}

impl Config {
    /// The effective configuration a session ran with (`<dir>/config.json`,
    /// written when it started).
    pub fn of_session(dir: &std::path::Path) -> anyhow::Result<Config> {
        use anyhow::Context;
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{} cannot be read: is {} a session directory? (a session writes it when it starts)",
                path.display(),
                dir.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is not a learner configuration (written by another version of learner-node?)",
                path.display()
            )
        })
    }

    /// For `serve-ui`: this configuration (the page's, from `source`) can
    /// render the models of the session in `dir`, which ran with `session`.
    /// The page renders and segments with its own configuration only: a
    /// session folder is data, and an external backend named in its
    /// `config.json` would run that file's commands. The folder says which
    /// kind of models it holds, so a different kind is refused, not misread.
    pub fn check_serves(
        &self,
        session: &Config,
        source: &str,
        dir: &std::path::Path,
    ) -> anyhow::Result<()> {
        let kind = |r: &ReconSection| match (r.backend, &r.external) {
            (Backend::External, Some(e)) => format!("external backend {:?}", e.name),
            (b, _) => format!("{b} backend"),
        };
        let (mine, theirs) = (kind(&self.recon), kind(&session.recon));
        if mine != theirs {
            bail!(
                "the models of {} were fitted with the {theirs}, and the page's configuration ({source}) names the {mine}: pass the learner config the session ran with (--config FILE). The page never takes its backend from a session folder: an external one would run the folder's commands",
                dir.display()
            );
        }
        if self.recon != session.recon {
            tracing::warn!(
                "the page's [recon] settings ({source}) differ from those {} ran with: the page loads and renders its models with its own",
                dir.display()
            );
        }
        if self.models.sam().is_some() != session.models.sam().is_some() {
            tracing::warn!(
                "{} segmented marks with {}, the page's configuration ({source}) with {}: marks made on this page are segmented by the page's",
                dir.display(),
                if session.models.sam().is_some() { "SAM" } else { "the built-in segmenter" },
                if self.models.sam().is_some() { "SAM" } else { "the built-in segmenter" },
            );
        }
        Ok(())
    }

    /// Checks values that parse but make no sense.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.session.steps < 2 {
            bail!(
                "session.steps must be at least 2 (got {})",
                self.session.steps
            );
        }
        if self.session.trajectories < 2 {
            bail!(
                "session.trajectories must be at least 2: preferences compare segments (got {})",
                self.session.trajectories
            );
        }
        if self.evaluation.trajectories < 1 {
            bail!("evaluation.trajectories must be at least 1");
        }
        if !self.link.domain.is_empty() {
            protocol::shm::check_domain(&self.link.domain)
                .map_err(|e| anyhow::anyhow!("link.domain: {e}"))?;
        }
        if !(0.0..=0.5).contains(&self.operator.mistake_rate) {
            bail!(
                "operator.mistake_rate must be within [0, 0.5] (got {})",
                self.operator.mistake_rate
            );
        }
        if !(0.0..=1.0).contains(&self.operator.whole_image_weight) {
            bail!(
                "operator.whole_image_weight must be within [0, 1] (got {}): 0 judges the ROI alone, 1 the whole image",
                self.operator.whole_image_weight
            );
        }
        if self.reward.folds > 20 {
            bail!(
                "reward.folds must be 0 or 1 (no cross-validation) or within 2..=20 (got {})",
                self.reward.folds
            );
        }
        self.ui.check()?;
        self.live.check()?;
        if self.recon.backend == Backend::External && self.recon.external.is_none() {
            bail!("recon.backend = \"external\" needs a [recon.external] table with name, train, render, work_dir, timeout_s");
        }
        if let Some(ext) = &self.recon.external {
            ext.check().map_err(anyhow::Error::msg)?;
        }
        if self.reward.ensemble < 1
            || self.ppo.batch_size < 1
            || self.ppo.n_steps < self.ppo.batch_size
        {
            bail!("reward.ensemble must be ≥ 1 and ppo.n_steps ≥ ppo.batch_size ≥ 1");
        }
        if !(self.ppo.learning_rate > 0.0 && self.reward.learning_rate > 0.0) {
            bail!("ppo.learning_rate and reward.learning_rate must be positive");
        }
        if self.models.sam_encoder_onnx.is_some() != self.models.sam_decoder_onnx.is_some() {
            bail!(
                "models.sam_encoder_onnx and models.sam_decoder_onnx must be given together (SAM needs both files) or both left out (the built-in click segmenter)"
            );
        }
        if self.roi.source == crate::roi::RoiSource::Operator
            && (self.roi.images < 1 || self.roi.images > self.session.steps)
        {
            bail!(
                "roi.images must be within 1..=session.steps ({}): the inspector marks that many of the first exploration segment's captures (got {})",
                self.session.steps,
                self.roi.images
            );
        }
        if !(self.roi.lift.cell_m > 0.0 && self.roi.lift.visible_tolerance_m > 0.0) {
            bail!("roi.lift.cell_m and roi.lift.visible_tolerance_m must be positive metres");
        }
        if !(self.roi.marker.click_error_px >= 0.0 && self.roi.marker.max_clicks_per_region >= 1) {
            bail!("roi.marker.click_error_px must be ≥ 0 and roi.marker.max_clicks_per_region ≥ 1");
        }
        for (key, v) in [
            ("link.connect_timeout_s", self.link.connect_timeout_s),
            ("link.move_timeout_s", self.link.move_timeout_s),
            ("link.lease_renewal_s", self.link.lease_renewal_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{key} must be a positive number of seconds (got {v})");
            }
        }
        Ok(())
    }

    /// The effective configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use startup::TomlConfig;
    use std::path::Path;

    #[test]
    fn the_configuration_reference_in_docs_is_the_structs_own() {
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/configuration.md");
        startup::reference::check_file::<Config>(
            &docs,
            "learner-node",
            &Config::default().to_toml(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn a_wrong_kind_fails_at_load_naming_the_file_the_key_and_the_choices() {
        for (text, key, choices) in [
            (
                "[recon]\nbackend = \"nerf\"\n",
                "backend",
                ["grid", "gaussians", "external"],
            ),
            (
                "[operator]\nkind = \"human\"\n",
                "kind",
                ["synthetic", "file", "web"],
            ),
        ] {
            let e = Config::parse(text, Path::new("l.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("l.toml") && e.contains(key), "{e}");
            for c in choices {
                assert!(e.contains(c), "{c} missing from: {e}");
            }
        }
        let ok = Config::parse("[recon]\nbackend = \"gaussians\"\n", Path::new("l.toml")).unwrap();
        assert_eq!(ok.recon.backend, Backend::Gaussians);
        assert_eq!("gaussians".parse::<Backend>().unwrap(), Backend::Gaussians);
        assert!("nerf".parse::<Backend>().unwrap_err().contains("\"grid\""));
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let e = Config::parse("[session]\nstpes = 3\n", Path::new("l.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("l.toml") && e.contains("stpes"), "{e}");
    }

    #[test]
    fn invalid_value_is_named() {
        let e = format!(
            "{:#}",
            Config::parse("[session]\nsteps = 1\n", Path::new("l.toml")).unwrap_err()
        );
        assert!(e.contains("session.steps"), "{e}");
    }

    #[test]
    fn the_inspectors_roi_is_configured_with_its_keys_named() {
        let ok = Config::parse(
            "[session]\nsteps = 8\n[roi]\nsource = \"operator\"\nimages = 8\n",
            Path::new("l.toml"),
        )
        .unwrap();
        assert_eq!(ok.roi.source, crate::roi::RoiSource::Operator);
        let e = format!(
            "{:#}",
            Config::parse(
                "[session]\nsteps = 4\n[roi]\nsource = \"operator\"\nimages = 6\n",
                Path::new("l.toml")
            )
            .unwrap_err()
        );
        assert!(
            e.contains("roi.images") && e.contains("session.steps"),
            "{e}"
        );
        // With the scene's masks the count is not used, so it is not checked.
        Config::parse("[session]\nsteps = 4\n", Path::new("l.toml")).unwrap();
        let e = format!(
            "{:#}",
            Config::parse("[roi]\nsource = \"sam\"\n", Path::new("l.toml")).unwrap_err()
        );
        assert!(e.contains("source") && e.contains("operator"), "{e}");
    }

    #[test]
    fn a_marks_file_that_is_not_marks_is_named_with_the_shape_it_needs() {
        let p = std::env::temp_dir().join(format!("prefview-marks-{}.json", std::process::id()));
        std::fs::write(&p, r#"[{"viewpoint": 3, "clicks": [{"x": 1}]}]"#).unwrap();
        let e = format!("{:#}", crate::roi::read_marks_file(&p).unwrap_err());
        assert!(
            e.contains("roi.marks_file") && e.contains("positive"),
            "{e}"
        );
        std::fs::write(
            &p,
            r#"[{"viewpoint": 3, "clicks": [{"x": 1.5, "y": 2, "positive": true}]}]"#,
        )
        .unwrap();
        let m = crate::roi::read_marks_file(&p).unwrap();
        assert_eq!(m[0].clicks[0].y, 2.0);
        let _ = std::fs::remove_file(&p);
    }
}
