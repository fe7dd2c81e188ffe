//! PrefView's system tests: one binary, a module per subject (and the
//! compose tests in a binary of their own, `tests/tests/compose`, so that
//! they have the machine to themselves). Both nodes run
//! as real processes (started the way a user starts them, from the
//! workspace's binaries: `cargo build --workspace --bins` first, as
//! `scripts/test` does), over real iceoryx2, ROS 2 and Docker.
//!
//! The modules run side by side (libtest's threads), so each test keeps to
//! what is its own: a unique iceoryx2 prefix (and for the fault matrix a
//! domain of its own, whose leftover files it checks), a unique ROS 2
//! namespace, ephemeral ports, its own temporary folders. Nothing here sets process-wide state
//! (environment variables, the current directory) while tests run.
//!
//! `cargo test -p tests --test system MODULE::` runs one module, e.g.
//! `cargo test -p tests --test system faults::`.

mod auth;
mod conformance;
mod deploy;
mod external;
mod faults;
mod fuzz;
mod live;
mod record;
mod reproducible;
mod roi;
mod ros2;
mod session;
mod soak;
mod table;
mod web;
mod web_marks;

/// The fuzz targets' allocation cap, on the threads running a target only.
#[global_allocator]
static ALLOCATOR: fuzz::Allocator = fuzz::Allocator;
