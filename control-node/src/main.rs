//! `control-node`: serves the arm and camera to a learner.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use control_node::camera::render;
use control_node::config::{Backend, Config};
use control_node::rig;
use control_node::service::EVALUATION_ID_BASE;
use control_node::viewpoints::ViewpointSet;
use protocol::ros2::Ros2Server;
use protocol::settings::TransportKind;
use protocol::shm::{ShmConfig, ShmServer};
use protocol::{serve, Encoding, Image, ImageLayout, ServeOptions};
use startup::TomlConfig;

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

/// Options every command that builds the cell takes.
#[derive(clap::Args)]
struct CellArgs {
    /// TOML config; embedded defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Scene file, or a shipped scene by name (overrides the config's `scene`).
    #[arg(long)]
    scene: Option<PathBuf>,
}

impl CellArgs {
    fn load(&self) -> anyhow::Result<Config> {
        let mut cfg = Config::load(self.config.as_deref())?;
        if let Some(s) = &self.scene {
            cfg.scene = Some(s.clone());
        }
        Ok(cfg)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Serve the arm over iceoryx2 or ROS 2 (`link.transport`) until Ctrl-C or SIGTERM.
    Serve {
        #[command(flatten)]
        cell: CellArgs,
        /// Overrides `shm.prefix`.
        #[arg(long)]
        prefix: Option<String>,
        /// Overrides `link.transport`: shm or ros2.
        #[arg(long)]
        transport: Option<TransportKind>,
        /// Overrides `ros2.namespace`.
        #[arg(long)]
        namespace: Option<String>,
        /// Overrides `ros2.interfaces`: this host's address on the arm LAN
        /// (repeat for several).
        #[arg(long = "interface", value_name = "ADDRESS")]
        interfaces: Vec<std::net::IpAddr>,
        /// Overrides `arm.backend`.
        #[arg(long, value_enum)]
        arm: Option<Backend>,
    },
    /// List the viewpoint set and write a plot of it.
    Viewpoints {
        #[command(flatten)]
        cell: CellArgs,
        /// Where the plot goes.
        #[arg(long, default_value = "viewpoints.png")]
        plot: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The headroom probe before any learning: how much of every region of
    /// interest random k-subsets of the candidates resolve, against the
    /// greedy cover (line of sight, ≤ 60° incidence, ≤ 0.5 mm per pixel).
    Probe {
        #[command(flatten)]
        cell: CellArgs,
        /// Views per subset (the paper's k).
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Random subsets drawn.
        #[arg(long, default_value_t = 1000)]
        subsets: usize,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Move to one viewpoint and write its capture (and ROI mask) as PNG.
    Capture {
        #[command(flatten)]
        cell: CellArgs,
        /// Candidate id, or 10000+ for evaluation viewpoints.
        #[arg(long)]
        viewpoint: u32,
        /// Output PNG; the mask goes to <stem>-roi.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// Dry run: plan one move and write the exact FollowJointTrajectory goal
    /// the UR backend would send (joint names and every point), without moving anything.
    Plan {
        #[command(flatten)]
        cell: CellArgs,
        /// Where the move starts: a viewpoint id (candidate, or 10000+ for
        /// evaluation viewpoints) or `home`.
        #[arg(long)]
        from: String,
        /// Where it goes: a viewpoint id or `home`.
        #[arg(long)]
        to: String,
        /// Where the goal goes, as JSON (control_msgs/action/FollowJointTrajectory goal fields).
        #[arg(long)]
        goal_json: PathBuf,
    },
    /// Ask the control node serving this config's link for a ping, as a
    /// learner would (a container healthcheck): exit status 0 when it answers.
    Ping {
        /// TOML config of the control node to ask; embedded defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Overrides `shm.prefix`.
        #[arg(long)]
        prefix: Option<String>,
        /// Overrides `link.transport`: shm or ros2.
        #[arg(long)]
        transport: Option<TransportKind>,
        /// How long to wait for the link and the answer, in seconds (a move in
        /// progress is finished before the ping is answered).
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
    },
    /// Inspect the configuration.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
    /// Make a new cell key for ROS 2 request authentication (mode 600; an
    /// existing file is never overwritten). Copy it to the learner's host and
    /// set `ros2.key_file` on both.
    Keygen {
        /// Where to write the key.
        #[arg(long)]
        out: PathBuf,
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
    /// Print the reference of every key (its default and meaning, from the
    /// config structs' doc comments) as a Markdown table.
    Reference {
        /// Write it into FILE's `<!-- begin control-node -->` block instead (how
        /// docs/configuration.md is made: scripts/config-reference).
        #[arg(long, value_name = "FILE")]
        into: Option<PathBuf>,
    },
    /// Print the configuration's JSON Schema (for an editor that checks
    /// TOML files against one, such as taplo).
    Schema,
}

fn main() {
    startup::tune_allocator();
    let open_files = startup::raise_open_file_limit();
    let cli = Cli::parse();
    startup::init_logging(cli.verbose);
    if let Some((before, now)) = open_files {
        tracing::debug!("open files: soft limit {now} (was {before})");
    }
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Keygen { out } => {
            protocol::auth::CellKeys::generate(&out)?;
            println!(
                "wrote a new cell key to {} (mode 600). Copy it to the learner's host (scp -p keeps the mode) and set ros2.key_file = \"{}\" in both nodes' configs.",
                out.display(),
                out.display()
            );
            Ok(())
        }
        Command::Config {
            action: ConfigAction::Show { config },
        } => {
            print!("{}", Config::load(config.as_deref())?.to_toml());
            Ok(())
        }
        Command::Config {
            action: ConfigAction::Reference { into },
        } => startup::reference::print_or_splice::<Config>("control-node", into.as_deref()),
        Command::Config {
            action: ConfigAction::Schema,
        } => {
            println!("{:#}", startup::reference::schema::<Config>());
            Ok(())
        }
        Command::Serve {
            cell,
            prefix,
            transport,
            namespace,
            interfaces,
            arm,
        } => {
            let mut cfg = cell.load()?;
            if !interfaces.is_empty() {
                cfg.ros2.interfaces = interfaces;
            }
            if let Some(p) = prefix {
                cfg.shm.prefix = p;
            }
            if let Some(t) = transport {
                cfg.link.transport = t;
            }
            if let Some(n) = namespace {
                cfg.ros2.namespace = n;
            }
            if let Some(a) = arm {
                cfg.arm.backend = a;
            }
            cfg.validate().context("invalid command-line override")?;
            serve_arm(&cfg)
        }
        Command::Ping {
            config,
            prefix,
            transport,
            timeout_s,
        } => {
            let mut cfg = Config::load(config.as_deref())?;
            if let Some(p) = prefix {
                cfg.shm.prefix = p;
            }
            if let Some(t) = transport {
                cfg.link.transport = t;
            }
            ping(&cfg, timeout_s)
        }
        Command::Viewpoints { cell, plot, json } => viewpoints(&cell.load()?, &plot, json),
        Command::Probe {
            cell,
            k,
            subsets,
            json,
        } => {
            let cfg = cell.load()?;
            let (scene, set) = build_set(&cfg)?;
            let opts = control_node::probe::ProbeOptions {
                k,
                subsets,
                ..Default::default()
            };
            let p = control_node::probe::probe(&scene, &rig::intrinsics(&cfg), &set, &opts);
            if json {
                println!("{}", serde_json::to_string_pretty(&p)?);
            } else {
                print!("{}", p.markdown());
            }
            Ok(())
        }
        Command::Capture {
            cell,
            viewpoint,
            out,
        } => capture(&cell.load()?, viewpoint, &out),
        Command::Plan {
            cell,
            from,
            to,
            goal_json,
        } => plan(&cell.load()?, &from, &to, &goal_json),
    }
}

fn serve_arm(cfg: &Config) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed))
        .context("cannot install the Ctrl-C handler")?;
    let options = ServeOptions {
        node_name: "control-node".into(),
        stop,
        lease: std::time::Duration::from_secs_f64(cfg.link.lease_s),
        ..Default::default()
    };
    // Claim the link before the (slow) viewpoint set, so a second node fails at once.
    let stats = match cfg.link.transport {
        TransportKind::Shm => {
            let c = &cfg.camera;
            let shm = ShmConfig {
                max_frame_bytes: (c.width * c.height * 4) as usize + 16 * 1024,
                ..cfg.shm.link()
            };
            let server = ShmServer::bind(&shm)
                .with_context(|| format!("cannot serve on shm prefix '{}'", cfg.shm.prefix))?;
            let mut service = backend_service(cfg, &options.stop)?;
            tracing::info!(prefix = %cfg.shm.prefix, backend = ?cfg.arm.backend, "control-node serving over iceoryx2");
            serve(server, &mut *service, &options)?
        }
        TransportKind::Ros2 => {
            let mut ros = cfg.ros2.resolve()?;
            // Only the simulated arm publishes what a driver would (tf, joints, camera).
            ros.publish_sensor_topics = cfg.arm.backend == Backend::Sim;
            let server = Ros2Server::bind(&ros, "control_node").with_context(|| {
                format!(
                    "cannot serve on ROS 2 namespace '{}' (domain {})",
                    ros.namespace, ros.domain_id
                )
            })?;
            let mut service = backend_service(cfg, &options.stop)?;
            tracing::info!(namespace = %ros.namespace, domain = ros.domain_id, backend = ?cfg.arm.backend, "control-node serving over ROS 2");
            serve(server, &mut *service, &options)?
        }
    };
    tracing::info!(
        requests = stats.requests,
        refused = stats.errors,
        "control-node stopped"
    );
    Ok(())
}

/// `control-node ping`: one liveness call over `cfg`'s link, as a learner makes it.
fn ping(cfg: &Config, timeout_s: f64) -> anyhow::Result<()> {
    use protocol::ros2::Ros2Client;
    use protocol::shm::ShmClient;
    use protocol::{ControlClient, Timeouts};
    if !(timeout_s.is_finite() && timeout_s > 0.0) {
        anyhow::bail!("--timeout-s {timeout_s}: give a positive number of seconds");
    }
    let wait = std::time::Duration::from_secs_f64(timeout_s);
    let timeouts = Timeouts {
        ping: wait,
        ..Timeouts::default()
    };
    let started = std::time::Instant::now();
    let (live, link) = match cfg.link.transport {
        TransportKind::Shm => {
            let transport = ShmClient::connect(&cfg.shm.link(), wait).with_context(|| {
                format!("no control node serves shm prefix '{}'", cfg.shm.prefix)
            })?;
            let live = ControlClient::new(transport, timeouts).liveness()?;
            (live, format!("iceoryx2 prefix '{}'", cfg.shm.prefix))
        }
        TransportKind::Ros2 => {
            let ros = cfg.ros2.resolve()?;
            let transport = Ros2Client::connect(&ros, wait).with_context(|| {
                format!(
                    "no control node serves ROS 2 namespace '{}' (domain {})",
                    ros.namespace, ros.domain_id
                )
            })?;
            let live = ControlClient::new(transport, timeouts).liveness()?;
            (
                live,
                format!(
                    "ROS 2 namespace '{}' (domain {})",
                    ros.namespace, ros.domain_id
                ),
            )
        }
    };
    println!(
        "{} on {link} answered in {:.0} ms: serving for {:.0} s, {} requests answered",
        live.node,
        started.elapsed().as_secs_f64() * 1e3,
        live.uptime_s,
        live.requests_served
    );
    Ok(())
}

/// The service of `cfg`'s backend; the UR backend cancels a running goal as
/// soon as `stop` is set (Ctrl-C, SIGTERM), not only between requests.
fn backend_service(
    cfg: &Config,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Box<dyn protocol::ControlService>> {
    Ok(match cfg.arm.backend {
        Backend::Sim => Box::new(rig::sim_service(cfg)?),
        Backend::Ur => Box::new(rig::ur_service(cfg, stop.clone())?),
    })
}

/// `control-node plan`: the same planning and checks as a real move, then the goal as JSON.
fn plan(cfg: &Config, from: &str, to: &str, out: &Path) -> anyhow::Result<()> {
    use control_node::interpolation::{sample_every, Waypoint};
    use control_node::planner::CONTROLLER_DT;
    let scene = rig::scene(cfg)?;
    let robot = rig::robot(cfg, &scene)?;
    let set = rig::viewpoint_set(cfg, &robot, &scene)?;
    let joints = |what: &str, arg: &str| -> anyhow::Result<Vec<f64>> {
        if arg == "home" {
            return Ok(robot.home.clone());
        }
        let id: u32 = arg.parse().map_err(|_| {
            anyhow::anyhow!("--{what} '{arg}': give a viewpoint id (`control-node viewpoints` lists them) or `home`")
        })?;
        let found = match id.checked_sub(EVALUATION_ID_BASE) {
            Some(i) => set.evaluation.get(i as usize),
            None => set.candidates.get(id as usize),
        };
        found.map(|r| r.joints.clone()).ok_or_else(|| {
            anyhow::anyhow!(
                "--{what} {id}: no such viewpoint (candidates are 0..{}, evaluation viewpoints {}..{})",
                set.candidates.len(),
                EVALUATION_ID_BASE,
                EVALUATION_ID_BASE as usize + set.evaluation.len()
            )
        })
    };
    let (q0, q1) = (joints("from", from)?, joints("to", to)?);
    let plan = robot.plan(&q0, &q1).context("the move is refused")?;
    let t = &plan.trajectory;
    // The limits layer's checks, from the start at rest.
    control_node::limits::check_trajectory(t, &robot.limits)
        .context("the limits layer refuses the move")?;
    robot
        .check_path(&Waypoint::at_rest(&q0), t)
        .context("the limits layer refuses the move")?;
    let goal =
        control_node::arm::ur::UrArm::goal(&robot.limits.names, t, cfg.ur.goal_time_tolerance_s);
    std::fs::write(out, serde_json::to_string_pretty(&goal)? + "\n")
        .with_context(|| format!("cannot write {}", out.display()))?;
    let (mut v, mut a) = (0.0f64, 0.0f64);
    for (_, c) in sample_every(&Waypoint::at_rest(&q0), &t.goal_points(), CONTROLLER_DT) {
        v = c.velocities.iter().fold(v, |m, x| m.max(x.abs()));
        a = c.accelerations.iter().fold(a, |m, x| m.max(x.abs()));
    }
    println!(
        "{from} -> {to}: {} points over {:.2} s{}, tool path {:.3} m; as the controller interpolates it every 2 ms, peak joint speed {v:.3} rad/s and acceleration {a:.3} rad/s² (limit {:.3}); goal written to {}",
        goal.trajectory.points.len(),
        t.duration(),
        if plan.via_home { " via home" } else { "" },
        plan.path_length_m,
        cfg.arm.max_acceleration_rad_s2,
        out.display()
    );
    Ok(())
}

fn build_set(cfg: &Config) -> anyhow::Result<(control_node::scene::Scene, ViewpointSet)> {
    let scene = rig::scene(cfg)?;
    let robot = rig::robot(cfg, &scene)?;
    let set = rig::viewpoint_set(cfg, &robot, &scene)?;
    Ok((scene, set))
}

fn viewpoints(cfg: &Config, plot: &Path, json: bool) -> anyhow::Result<()> {
    let (scene, set) = build_set(cfg)?;
    let row = |id: u32, r: &control_node::viewpoints::Reachable| {
        let p = r.world_from_camera.translation.vector;
        let d = (nalgebra::Point3::from(p) - set.target).norm();
        serde_json::json!({"id": id, "position_m": [p.x, p.y, p.z], "distance_to_target_m": d,
            "joints_deg": r.joints.iter().map(|q| q.to_degrees()).collect::<Vec<_>>()})
    };
    let a = set.candidates.len();
    let finite: Vec<f64> = set
        .path_cost_m
        .iter()
        .copied()
        .filter(|c| c.is_finite() && *c > 0.0)
        .collect();
    if json {
        let out = serde_json::json!({
            "scene": scene.name,
            "candidates": set.candidates.iter().enumerate().map(|(i, r)| row(i as u32, r)).collect::<Vec<_>>(),
            "evaluation": set.evaluation.iter().enumerate().map(|(i, r)| row(EVALUATION_ID_BASE + i as u32, r)).collect::<Vec<_>>(),
            "rejected": set.rejected,
            "path_cost_m": set.path_cost_m.iter().map(|c| if c.is_finite() { serde_json::json!(c) } else { serde_json::Value::Null }).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "scene {}: {} candidates ({} of {} dropped: {:?}), {} evaluation viewpoints",
            scene.name,
            a,
            set.rejected.total(),
            cfg.viewpoints.count + cfg.viewpoints.closeup_count,
            set.rejected,
            set.evaluation.len()
        );
        println!(
            "{:>6}  {:>22}  {:>8}  joints [deg]",
            "id", "camera position [m]", "dist [m]"
        );
        for (i, r) in set.candidates.iter().enumerate() {
            print_row(i as u32, r, &set);
        }
        for (i, r) in set.evaluation.iter().enumerate() {
            print_row(EVALUATION_ID_BASE + i as u32, r, &set);
        }
        let mean = finite.iter().sum::<f64>() / finite.len().max(1) as f64;
        println!(
            "path cost between candidates: mean {mean:.3} m, max {:.3} m",
            finite.iter().cloned().fold(0.0, f64::max)
        );
    }
    control_node::plot::plot_viewpoints(plot, &scene, &set)?;
    eprintln!("plot written to {}", plot.display());
    Ok(())
}

fn print_row(id: u32, r: &control_node::viewpoints::Reachable, set: &ViewpointSet) {
    let p = r.world_from_camera.translation.vector;
    let d = (nalgebra::Point3::from(p) - set.target).norm();
    let j: Vec<String> = r
        .joints
        .iter()
        .map(|q| format!("{:7.1}", q.to_degrees()))
        .collect();
    println!(
        "{id:>6}  ({:6.3}, {:6.3}, {:6.3})  {d:8.3}  {}",
        p.x,
        p.y,
        p.z,
        j.join(" ")
    );
}

fn capture(cfg: &Config, viewpoint: u32, out: &Path) -> anyhow::Result<()> {
    let (scene, set) = build_set(cfg)?;
    let r = if viewpoint >= EVALUATION_ID_BASE {
        set.evaluation
            .get((viewpoint - EVALUATION_ID_BASE) as usize)
    } else {
        set.candidates.get(viewpoint as usize)
    };
    let r = r.with_context(|| {
        format!(
            "no viewpoint {viewpoint}: candidates are 0..{}, evaluation {EVALUATION_ID_BASE}..{}",
            set.candidates.len(),
            EVALUATION_ID_BASE as usize + set.evaluation.len()
        )
    })?;
    let k = rig::intrinsics(cfg);
    let mut img = vec![0u8; (k.width * k.height * 3) as usize];
    let mut mask = vec![0u8; (k.width * k.height) as usize];
    render(
        &scene,
        &k,
        &r.world_from_camera,
        &cfg.camera.render,
        1,
        &mut img,
        Some(&mut mask),
    );
    pictures::write_png(
        out,
        &Image::new(ImageLayout::packed(k.width, k.height, Encoding::Rgb8), img)?,
    )?;
    let mask_path = out.with_file_name(format!(
        "{}-roi.png",
        out.file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("capture")
    ));
    pictures::write_png(
        &mask_path,
        &Image::new(
            ImageLayout::packed(k.width, k.height, Encoding::Mono8),
            mask,
        )?,
    )?;
    eprintln!("wrote {} and {}", out.display(), mask_path.display());
    Ok(())
}
