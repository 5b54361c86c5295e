//! Developer diagnostics: with the environment variable `DDSO_DEBUG` set, the odometry prints
//! one line per tracked frame, initializer step and keyframe (window size, points, energies,
//! residual states, marginalization prior) to stderr. Off by default and read once.

use std::sync::OnceLock;

/// Whether `DDSO_DEBUG` is set.
pub fn enabled() -> bool {
    static ENABLED: OnceLock<bool> = OnceLock::new();
    *ENABLED.get_or_init(|| std::env::var_os("DDSO_DEBUG").is_some())
}
