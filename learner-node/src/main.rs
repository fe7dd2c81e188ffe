//! `learner-node`: runs PrefView sessions against a control node.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use learner_node::config::Config;
use learner_node::demo::{default_session_root, run_demo, DemoOptions};
use learner_node::session::{new_session_dir, run_session};
use protocol::ros2::Ros2Client;
use protocol::settings::TransportKind;
use protocol::shm::ShmClient;
use protocol::{ControlClient, Timeouts};
use startup::TomlConfig;

/// PrefView learner node: learns from an operator's preferences where the camera should look.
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
    /// The main job: start a simulated control node and run a full session on this host.
    Demo {
        /// Learner TOML config; embedded defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Control-node TOML config passed to the child.
        #[arg(long)]
        control_config: Option<PathBuf>,
        /// The control-node executable (default: next to this one).
        #[arg(long)]
        control_bin: Option<PathBuf>,
        /// Session directory (default: a new one under ./sessions/).
        #[arg(long)]
        session_dir: Option<PathBuf>,
        /// Serve the session live to Foxglove (sets `live.foxglove`).
        #[arg(long)]
        live: bool,
    },
    /// Run a session against a control node that is already serving.
    Session {
        /// Learner TOML config; embedded defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Overrides `link.prefix`.
        #[arg(long)]
        prefix: Option<String>,
        /// Overrides `link.transport`: shm or ros2.
        #[arg(long)]
        transport: Option<protocol::settings::TransportKind>,
        /// Overrides `ros2.namespace`.
        #[arg(long)]
        namespace: Option<String>,
        /// Overrides `ros2.interfaces`: this host's address on the arm LAN
        /// (repeat for several).
        #[arg(long = "interface", value_name = "ADDRESS")]
        interfaces: Vec<std::net::IpAddr>,
        /// Session directory (default: a new one under ./sessions/).
        #[arg(long)]
        session_dir: Option<PathBuf>,
        /// Serve the session live to Foxglove (sets `live.foxglove`).
        #[arg(long)]
        live: bool,
    },
    /// Whether a learner is running the session in DIR (a container
    /// healthcheck): exit status 0 when its liveness file is fresh.
    Status {
        /// The session directory.
        #[arg(long)]
        session_dir: PathBuf,
        /// Older than this, in seconds, and the learner counts as gone.
        #[arg(long, default_value_t = 15.0)]
        max_age_s: f64,
    },
    /// Inspect a session recording (`session.mcap`).
    Record {
        #[command(subcommand)]
        action: RecordAction,
    },
    /// Train the reward model and the policy again from a recording, without
    /// the arm, and write a new report.
    Replay {
        /// The recording (a session directory's `session.mcap`).
        file: PathBuf,
        /// New directory for the replayed session (default: a new one under ./sessions/).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Learner TOML config; the recorded one when absent.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Serve the operator's page for a session directory (a running session's,
    /// or one whose questions are still open) until Ctrl-C.
    ServeUi {
        /// The session directory.
        #[arg(long)]
        session_dir: PathBuf,
        /// Learner TOML config (its `[ui]` table); embedded defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Overrides `ui.port` (0: a free one).
        #[arg(long)]
        port: Option<u16>,
    },
    /// The paper's Table II over scenes × seeds × backends, with confidence
    /// intervals, and RLHF's gain against the number of preference queries.
    /// Each run is a whole demo; run it again to resume.
    Table {
        /// Learner TOML config every run starts from; `learner-node/assets/table.toml` (the demo's with 8 evaluation starts) when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Control-node TOML config every run starts from (its `scene` is set per run); the demo's when absent.
        #[arg(long)]
        control_config: Option<PathBuf>,
        /// The control-node executable (default: next to this one).
        #[arg(long)]
        control_bin: Option<PathBuf>,
        /// Shipped scene names or scene files.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "castellated-2x2,bricks-bored-2x3,tiles-gaps-3x3"
        )]
        scenes: Vec<String>,
        /// Session seeds.
        #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
        seeds: Vec<u64>,
        /// Reconstruction backends, a table each.
        #[arg(long, value_delimiter = ',', default_value = "grid")]
        backends: Vec<learner_node::config::Backend>,
        /// Query budgets of the curve (first backend and seed, every scene);
        /// `--queries` with no value for no curve.
        #[arg(long, value_delimiter = ',', num_args = 0.., default_value = "24,48,96,200")]
        queries: Vec<u32>,
        /// Where the runs and the table go.
        #[arg(long, default_value = "table")]
        out: PathBuf,
    },
    /// Inspect the configuration.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
}

#[derive(Subcommand)]
enum RecordAction {
    /// Report the channels, message counts and time range of FILE, decoding
    /// every message; a truncated or damaged file is recovered into a new one
    /// (exit status 3 when the file was damaged).
    Check {
        /// The MCAP file (e.g. a session directory's `session.mcap`).
        file: PathBuf,
        /// Where to write the recovered file (default: FILE with `.recovered.mcap`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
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
        /// Write it into FILE's `<!-- begin learner-node -->` block instead (how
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
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    if let Err(e) = ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed)) {
        eprintln!("error: cannot install the Ctrl-C handler: {e}");
        std::process::exit(2);
    }
    match run(cli, &stop) {
        Ok(()) if stop.load(Ordering::Relaxed) => {
            eprintln!("interrupted; everything captured so far is in the session directory");
            std::process::exit(130);
        }
        Ok(()) => {}
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(if stop.load(Ordering::Relaxed) { 130 } else { 1 });
        }
    }
}

fn run(cli: Cli, stop: &AtomicBool) -> anyhow::Result<()> {
    match cli.command {
        Command::Config {
            action: ConfigAction::Show { config },
        } => {
            print!("{}", Config::load(config.as_deref())?.to_toml());
        }
        Command::Config {
            action: ConfigAction::Reference { into },
        } => startup::reference::print_or_splice::<Config>("learner-node", into.as_deref())?,
        Command::Config {
            action: ConfigAction::Schema,
        } => println!("{:#}", startup::reference::schema::<Config>()),
        Command::Record {
            action: RecordAction::Check { file, out, json },
        } => {
            let rec = learner_node::record::read(&file)?;
            let report = learner_node::record::check(&rec);
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{report}");
            }
            if rec.damage.is_some() {
                let out = out.unwrap_or_else(|| file.with_extension("recovered.mcap"));
                let n = learner_node::record::recover(&rec, &out)?;
                eprintln!("recovered {n} whole messages into {}", out.display());
                std::process::exit(3);
            }
        }
        Command::ServeUi {
            session_dir,
            config,
            port,
        } => {
            let source = match &config {
                Some(p) => p.display().to_string(),
                None => "the embedded defaults".to_string(),
            };
            let mut config = Config::load(config.as_deref())?;
            if let Some(p) = port {
                config.ui.port = p;
            }
            // The page's own backend and segmenter, never the folder's: its
            // config.json only says which kind of models it holds.
            let session = Config::of_session(&session_dir)?;
            config.check_serves(&session, &source, &session_dir)?;
            let parts = learner_node::web::PageParts {
                backend: config.recon.backend(),
                segmenter: config.roi.segmenter(config.models.sam().as_ref())?,
            };
            let ui = learner_node::web::UiServer::start(&config.ui, &session_dir, parts)?;
            ui.announce();
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(100));
            }
            ui.stop();
        }
        Command::Replay { file, out, config } => {
            let config = match config {
                Some(p) => Some(Config::load(Some(&p))?),
                None => None,
            };
            let out = out.unwrap_or_else(|| new_session_dir(default_session_root()));
            let report = learner_node::replay::replay(&file, &out, config, stop)?;
            print!("{}", learner_node::report::markdown(&report));
            println!("replayed session directory: {}", out.display());
        }
        Command::Table {
            config,
            control_config,
            control_bin,
            scenes,
            seeds,
            backends,
            queries,
            out,
        } => {
            let config = match config {
                Some(p) => Config::load(Some(&p))?,
                None => learner_node::demo::table_config()?,
            };
            let control_config = match control_config {
                Some(p) => std::fs::read_to_string(&p)
                    .with_context(|| format!("cannot read {}", p.display()))?,
                None => learner_node::demo::DEMO_CONTROL_CONFIG.to_string(),
            };
            let table = learner_node::table::run_table(
                &learner_node::table::TableOptions {
                    out: out.clone(),
                    config: config.clone(),
                    control_config,
                    control_bin,
                    scenes,
                    seeds,
                    backends,
                    queries,
                },
                stop,
            )?;
            print!("{}", learner_node::table::markdown(&table, &config));
            println!("table directory: {}", out.display());
        }
        Command::Demo {
            config,
            control_config,
            control_bin,
            session_dir,
            live,
        } => {
            let mut config = match config {
                Some(p) => Config::load(Some(&p))?,
                None => learner_node::demo::demo_config()?,
            };
            config.live.foxglove |= live;
            let session_dir =
                session_dir.unwrap_or_else(|| new_session_dir(default_session_root()));
            let report = run_demo(
                &DemoOptions {
                    control_bin,
                    control_config,
                    session_dir: session_dir.clone(),
                    config,
                },
                stop,
            )?;
            print!("{}", learner_node::report::markdown(&report));
            println!("session directory: {}", session_dir.display());
        }
        Command::Status {
            session_dir,
            max_age_s,
        } => {
            let age = learner_node::alive::age(&session_dir)?;
            if age.as_secs_f64() > max_age_s {
                anyhow::bail!(
                    "the learner of {} was last heard from {:.0} s ago (more than {max_age_s:.0} s): it is stopped or gone",
                    session_dir.display(),
                    age.as_secs_f64()
                );
            }
            println!(
                "the learner of {} is running (heard from {:.1} s ago)",
                session_dir.display(),
                age.as_secs_f64()
            );
        }
        Command::Session {
            config,
            prefix,
            transport,
            namespace,
            interfaces,
            session_dir,
            live,
        } => {
            let mut config = Config::load(config.as_deref())?;
            config.live.foxglove |= live;
            if let Some(p) = prefix {
                config.link.prefix = p;
            }
            if let Some(t) = transport {
                config.link.transport = t;
            }
            if !interfaces.is_empty() {
                config.ros2.interfaces = interfaces;
            }
            if let Some(n) = namespace {
                config.ros2.namespace = n;
            }
            let session_dir =
                session_dir.unwrap_or_else(|| new_session_dir(default_session_root()));
            let timeouts = Timeouts {
                move_and_capture: Duration::from_secs_f64(config.link.move_timeout_s),
                ..Timeouts::default()
            };
            let wait = Duration::from_secs_f64(config.link.connect_timeout_s);
            let _alive = learner_node::alive::Heartbeat::start(&session_dir)?;
            let identity = learner_node::files::learner_identity(&session_dir)?;
            let report = match config.link.transport {
                TransportKind::Shm => {
                    let transport = ShmClient::connect(&config.link.shm(), wait)
                        .context("no control node to talk to")?
                        .with_identity(identity);
                    let mut client = ControlClient::new(transport, timeouts);
                    run_session(&mut client, &config, &session_dir, stop)?
                }
                TransportKind::Ros2 => {
                    let ros = config.ros2.resolve()?;
                    let transport = Ros2Client::connect(&ros, wait)
                        .context("no control node to talk to over ROS 2")?
                        .with_identity(identity);
                    let mut client = ControlClient::new(transport, timeouts);
                    run_session(&mut client, &config, &session_dir, stop)?
                }
            };
            print!("{}", learner_node::report::markdown(&report));
            println!("session directory: {}", session_dir.display());
        }
    }
    Ok(())
}
