//! Serves the deterministic pattern service over iceoryx2 on the prefix given
//! as the first argument: the peer process of the shared-memory conformance tests.

use protocol::shm::{ShmConfig, ShmServer};
use protocol::testing::PatternService;
use protocol::{serve, ServeOptions};

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let prefix = std::env::args()
        .nth(1)
        .ok_or_else(|| anyhow::anyhow!("usage: conformance-peer PREFIX"))?;
    let server = match ShmServer::bind(&ShmConfig::new(&prefix)) {
        Ok(s) => s,
        Err(e) => {
            println!("bind failed: {e}");
            std::process::exit(2);
        }
    };
    println!("ready on {prefix}");
    serve(
        server,
        &mut PatternService::default(),
        &ServeOptions::default(),
    )?;
    Ok(())
}
