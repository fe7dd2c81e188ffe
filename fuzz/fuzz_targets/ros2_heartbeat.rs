#![no_main]

#[global_allocator]
static ALLOCATOR: prefview_fuzz::Capped = prefview_fuzz::Capped;

libfuzzer_sys::fuzz_target!(|data: &[u8]| prefview_fuzz::ros2_heartbeat(data));
