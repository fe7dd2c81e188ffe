//! Serves the deterministic pattern service: the peer process of the
//! conformance tests.
//!
//! `conformance-peer PREFIX` serves over iceoryx2 on PREFIX;
//! `conformance-peer ros2 DOMAIN NAMESPACE [ADDRESS]` over ROS 2 (loopback,
//! or the interface with ADDRESS).

use protocol::ros2::{Ros2Config, Ros2Server};
use protocol::shm::{ShmConfig, ShmServer};
use protocol::{serve, ServeOptions};
use test_support::PatternService;

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: conformance-peer PREFIX | conformance-peer ros2 DOMAIN NAMESPACE [ADDRESS]";
    let options = ServeOptions::default();
    let mut service = PatternService::default();
    match args.first().map(String::as_str) {
        Some("ros2") => {
            let (Some(domain), Some(ns)) = (args.get(1), args.get(2)) else {
                anyhow::bail!(usage);
            };
            let mut config = Ros2Config::loopback(domain.parse()?, ns.as_str());
            if let Some(addr) = args.get(3) {
                config.only_networks = vec![addr.parse()?];
            }
            let server = match Ros2Server::bind(&config, "conformance_peer") {
                Ok(s) => s,
                Err(e) => {
                    println!("bind failed: {e}");
                    std::process::exit(2);
                }
            };
            println!("ready on {ns}");
            serve(server, &mut service, &options)?;
        }
        Some(prefix) => {
            let server = match ShmServer::bind(&ShmConfig::new(prefix)) {
                Ok(s) => s,
                Err(e) => {
                    println!("bind failed: {e}");
                    std::process::exit(2);
                }
            };
            println!("ready on {prefix}");
            serve(server, &mut service, &options)?;
        }
        None => anyhow::bail!(usage),
    }
    Ok(())
}
