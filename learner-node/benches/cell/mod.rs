//! The default simulated cell at a given camera size, as the benches use it:
//! its scene, candidate and evaluation viewpoints, and views shot there.

use control_node::camera::{render, RenderOptions};
use control_node::config::{CameraSection, Config};
use control_node::rig;
use control_node::scene::Scene;
use control_node::viewpoints::ViewpointSet;
use learner_node::recon::View;
use nalgebra::Isometry3;
use protocol::CameraIntrinsics;

/// `var` parsed, or `default` when it is not set; panics naming a value that does not parse.
#[allow(dead_code)] // not every bench that includes this module uses it
pub fn env<T: std::str::FromStr>(var: &str, default: T) -> T {
    std::env::var(var)
        .ok()
        .map(|v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{var}={v} does not parse"))
        })
        .unwrap_or(default)
}

pub struct Cell {
    pub scene: Scene,
    pub set: ViewpointSet,
    pub k: CameraIntrinsics,
}

impl Cell {
    /// The default control config's cell with the camera at `w`×`h`.
    #[allow(dead_code)] // not every bench that includes this module uses it
    pub fn new(w: u32, h: u32) -> Self {
        let cfg = Config {
            camera: CameraSection {
                width: w,
                height: h,
                ..Default::default()
            },
            ..Config::default()
        };
        let scene = rig::scene(&cfg).unwrap();
        let robot = rig::robot(&cfg, &scene).unwrap();
        let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
        let k = rig::intrinsics(&cfg);
        Self { scene, set, k }
    }

    /// The demo's cell (`learner-node/assets/demo-control.toml`) in `scene`.
    #[allow(dead_code)] // not every bench that includes this module uses it
    pub fn demo(scene: &str) -> (Self, Config) {
        use startup::TomlConfig;
        let mut cfg = Config::parse(
            learner_node::demo::DEMO_CONTROL_CONFIG,
            std::path::Path::new("demo-control.toml"),
        )
        .unwrap();
        cfg.scene = Some(scene.into());
        let scene = rig::scene(&cfg).unwrap();
        let robot = rig::robot(&cfg, &scene).unwrap();
        let set = rig::viewpoint_set(&cfg, &robot, &scene).unwrap();
        let k = rig::intrinsics(&cfg);
        (Self { scene, set, k }, cfg)
    }

    /// Every candidate's view and every evaluation view, in the set's order.
    #[allow(dead_code)] // not every bench that includes this module uses it
    pub fn shoot_all(&self) -> (Vec<View>, Vec<View>) {
        let shoot = |v: &[control_node::viewpoints::Reachable]| {
            v.iter().map(|c| self.shoot(&c.world_from_camera)).collect()
        };
        (shoot(&self.set.candidates), shoot(&self.set.evaluation))
    }

    /// The simulated camera's view from `pose`, with the scene's ROI mask.
    pub fn shoot(&self, pose: &Isometry3<f64>) -> View {
        let (w, h) = (self.k.width as usize, self.k.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        let mut mask = vec![0u8; w * h];
        render(
            &self.scene,
            &self.k,
            pose,
            &RenderOptions::default(),
            1,
            &mut rgb,
            Some(&mut mask),
        );
        View {
            rgb,
            mask: Some(mask),
            world_from_camera: *pose,
            intrinsics: self.k,
        }
    }
}
