//! Opening a session: the folder (locked, its config written), the control
//! node's description checked, the store, capture cache and recording, the
//! operator's page and the live view, the networks the configuration names;
//! and the ground truth at the held-out evaluation viewpoints.

use std::fs;
use std::path::Path;
use std::sync::atomic::AtomicBool;

use anyhow::{bail, Context};
use protocol::{ClientTransport, ControlClient};

use super::{Mode, Session};
use crate::cache::CaptureCache;
use crate::config::Config;
use crate::features::PooledFeatures;
use crate::files::write_json;
use crate::operator::OperatorKind;
use crate::record::{self, Recorder};
use crate::results::{EvalView, RoundRecord};
use crate::store::Store;

/// What a session holds for as long as it runs, besides its state: the
/// folder's lock, the operator's page (stopped when this is dropped) and
/// the live view.
pub(super) struct Held {
    _lock: crate::files::SessionLock,
    _ui: Option<StopOnDrop>,
    _live: Option<std::sync::Arc<crate::live::Live>>,
}

struct StopOnDrop(Option<crate::web::UiServer>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        if let Some(ui) = self.0.take() {
            ui.stop();
        }
    }
}

impl<'a, T: ClientTransport> Session<'a, T> {
    /// Opens (or reopens, to resume) the session in `dir` against the
    /// control node behind `client`.
    pub(super) fn open(
        client: &'a mut ControlClient<T>,
        cfg: &Config,
        dir: &Path,
        stop: &'a AtomicBool,
        mode: Mode,
    ) -> anyhow::Result<(Held, Self)> {
        // The live view first, so a client that connects sees the session from its start.
        let live = match (cfg.live.foxglove, mode) {
            (true, Mode::Live) => Some(crate::live::Live::start(&cfg.live)?),
            _ => None,
        };
        fs::create_dir_all(dir.join("recon"))
            .with_context(|| format!("cannot create session directory {}", dir.display()))?;
        // One process runs a folder; the lock goes with this process however it ends.
        let lock = crate::files::lock_session_dir(dir)?;
        write_json(&dir.join("config.json"), cfg)?;
        let description = client.describe().context("describe failed")?;
        let a = description.candidates.len();
        let steps = cfg.session.steps as usize;
        if a < steps {
            bail!("the control node offers {a} candidate viewpoints but session.steps is {steps}; lower session.steps or widen the viewpoint set");
        }
        if description.evaluation.is_empty() {
            bail!("the control node offers no evaluation viewpoints; the session cannot score reconstructions (control config viewpoints.evaluation_count)");
        }
        write_json(&dir.join("description.json"), &description)?;
        let store = Store::open(&dir.join("preferences.sqlite"))?;
        // The operator's page, for the whole session (stopped when it ends, however it ends).
        let ui = match (cfg.operator.kind, mode) {
            (OperatorKind::Web, Mode::Live) => {
                let parts = crate::web::PageParts {
                    backend: cfg.recon.backend(),
                    segmenter: cfg.roi.segmenter(cfg.models.sam().as_ref())?,
                };
                let ui = crate::web::UiServer::start(&cfg.ui, dir, parts)?;
                ui.announce();
                Some(StopOnDrop(Some(ui)))
            }
            _ => None,
        };
        let mut cache = CaptureCache::open(&dir.join("captures"))?;
        if cfg.roi.source == crate::roi::RoiSource::Operator {
            // The camera's masks are the reference only: every step waits for the inspector's.
            cache.use_operator_masks(&dir.join(crate::roi::MASKS_DIR));
        }
        let rounds: Vec<RoundRecord> = fs::read_to_string(dir.join("rounds.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        let k = description.intrinsics;
        let recorder = match mode {
            Mode::Live => {
                let path = dir.join(record::FILE_NAME);
                let resumed = path.exists();
                let mut r = Recorder::open(&path)?;
                if let Some(l) = &live {
                    r.set_live(l.clone());
                }
                r.json(
                    record::SESSION_TOPIC,
                    &record::SessionRecord {
                        config: serde_json::to_value(cfg)?,
                        description: description.clone(),
                        resumed,
                        version: env!("CARGO_PKG_VERSION").into(),
                    },
                )?;
                Some(r)
            }
            Mode::Replay => None,
        };
        let session = Session {
            recorder,
            round: 0,
            visited: vec![],
            client,
            cfg: cfg.clone(),
            dir: dir.to_path_buf(),
            stop,
            k,
            cache,
            store,
            backend: cfg.recon.backend(),
            eval: vec![],
            rounds,
            lpips: match &cfg.models.lpips_onnx {
                Some(p) => Some(
                    crate::onnx::Lpips::load(p, k.width as usize, k.height as usize)
                        .context("models.lpips_onnx")?,
                ),
                None => None,
            },
            features: match &cfg.models.features_onnx {
                Some(p) => {
                    let [w, h] = cfg.models.features_input;
                    Box::new(
                        crate::onnx::OnnxFeatures::load(p, w as usize, h as usize, 6, 8)
                            .context("models.features_onnx")?,
                    )
                }
                None => Box::new(PooledFeatures),
            },
            description,
        };
        let held = Held {
            _lock: lock,
            _ui: ui,
            _live: live,
        };
        Ok((held, session))
    }

    /// Captures the held-out evaluation viewpoints the cache does not hold
    /// yet: the ground truth every reconstruction is scored against.
    pub(super) fn capture_ground_truth(&mut self) -> anyhow::Result<()> {
        let eval_ids: Vec<u32> = self.description.evaluation.iter().map(|v| v.id).collect();
        for &id in &eval_ids {
            if !self.cache.contains(id) {
                self.capture(id)?;
            }
        }
        self.eval = self
            .description
            .evaluation
            .iter()
            .map(|v| {
                let c = self.cache.get(v.id).unwrap();
                EvalView {
                    pose: c.meta.world_from_camera.to_isometry().expect("pose"),
                    rgb: c.rgb.clone(),
                    mask: c.mask.clone(),
                    roi_kind: v.roi_kind.clone(),
                }
            })
            .collect();
        Ok(())
    }
}
