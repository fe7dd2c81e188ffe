//! The path to the GPU tools: export a segment as a nerfstudio / Instant-NGP
//! dataset and run a configured trainer on it (filled in by the external backend work).
