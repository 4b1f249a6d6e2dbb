//! The clock of the timings qemesh reports: `std::time::Instant` natively; on wasm32,
//! where std's clock panics, web-time's `Instant` (the browser's or Deno's
//! `performance.now()`) with the same API.
#[cfg(not(target_arch = "wasm32"))]
pub use std::time::Instant;
#[cfg(target_arch = "wasm32")]
pub use web_time::Instant;
