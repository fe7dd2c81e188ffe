//! `control-node`: serves the arm and camera to a learner.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use control_node::arm::sim::{CheckerCamera, SimArm};
use control_node::config::{Backend, Config};
use control_node::service::{ArmService, ServiceParts};
use control_node::viewpoints::{look_at, sample_cap};
use nalgebra::Point3;
use protocol::shm::{ShmConfig, ShmServer};
use protocol::{serve, CameraIntrinsics, Encoding, ImageLayout, ServeOptions};

/// PrefView control node: arm motion and capture for the learner.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    /// More log output (-v debug, -vv trace); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the arm over iceoryx2 until Ctrl-C or SIGTERM.
    Serve {
        /// TOML config; embedded defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Overrides `shm.prefix`.
        #[arg(long)]
        prefix: Option<String>,
        /// Overrides `arm.backend`.
        #[arg(long, value_enum)]
        arm: Option<Backend>,
    },
    /// Inspect the configuration.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
}

#[derive(Subcommand)]
enum ConfigAction {
    /// Print the effective configuration (defaults merged with FILE) as TOML.
    Show {
        /// TOML config; embedded defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

fn main() {
    let cli = Cli::parse();
    init_logging(cli.verbose);
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Config {
            action: ConfigAction::Show { config },
        } => {
            print!("{}", Config::load(config.as_deref())?.to_toml());
            Ok(())
        }
        Command::Serve {
            config,
            prefix,
            arm,
        } => {
            let mut cfg = Config::load(config.as_deref())?;
            if let Some(p) = prefix {
                cfg.shm.prefix = p;
            }
            if let Some(a) = arm {
                cfg.arm.backend = a;
            }
            cfg.validate().context("invalid command-line override")?;
            serve_arm(&cfg)
        }
    }
}

fn build_service(cfg: &Config) -> ArmService {
    let c = &cfg.camera;
    let scale = c.width as f64 / 640.0;
    let intrinsics = CameraIntrinsics {
        width: c.width,
        height: c.height,
        fx: c.fx_at_640 * scale,
        fy: c.fy_at_640 * scale,
        cx: c.width as f64 / 2.0,
        cy: c.height as f64 / 2.0,
    };
    let v = &cfg.viewpoints;
    let target = Point3::from(v.look_at);
    let candidates = sample_cap(v, v.count, v.seed);
    let evaluation = sample_cap(v, v.evaluation_count, v.seed ^ 0xe7a1);
    let a = candidates.len();
    let path_cost_m = (0..a * a)
        .map(|k| {
            (candidates[k / a].translation.vector - candidates[k % a].translation.vector).norm()
        })
        .collect();
    let home = look_at(target + nalgebra::Vector3::new(-0.2, 0.0, 0.3), target);
    let camera = CheckerCamera {
        layout: ImageLayout::packed(c.width, c.height, Encoding::Rgb8),
        fx: intrinsics.fx,
        fy: intrinsics.fy,
        cx: intrinsics.cx,
        cy: intrinsics.cy,
        roi_center: target,
        roi_radius: 0.04,
    };
    ArmService::new(ServiceParts {
        arm: Box::new(SimArm::new(home, cfg.arm.sim_time_scale)),
        camera: Box::new(camera),
        intrinsics,
        scene: "checker".into(),
        backend: "sim".into(),
        candidates,
        evaluation,
        path_cost_m,
        rejected: 0,
        roi_mask: c.roi_mask,
    })
}

fn serve_arm(cfg: &Config) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))
        .context("cannot install the Ctrl-C handler")?;
    let mut service = build_service(cfg);
    let c = &cfg.camera;
    let shm = ShmConfig {
        max_frame_bytes: (c.width * c.height * 4) as usize + 16 * 1024,
        ..ShmConfig::new(&cfg.shm.prefix)
    };
    let server = ShmServer::bind(&shm)
        .with_context(|| format!("cannot serve on shm prefix '{}'", cfg.shm.prefix))?;
    tracing::info!(prefix = %cfg.shm.prefix, backend = ?cfg.arm.backend, "control-node serving");
    let options = ServeOptions {
        node_name: "control-node".into(),
        stop,
        ..Default::default()
    };
    let stats = serve(server, &mut service, &options)?;
    tracing::info!(
        requests = stats.requests,
        refused = stats.errors,
        "control-node stopped"
    );
    Ok(())
}
