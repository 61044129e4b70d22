//! d2vla: an inference engine for dual-memory, dual-frequency
//! vision-language-action policies (D²-VLA on π0.5), written as WGSL compute
//! kernels on wgpu. This crate is the facade over the workspace's crates and
//! the `d2vla` command-line tool.
//!
//! The README follows; its examples run as doctests (on the adapter
//! [`kernels::Gpu::new`] picks), so what it shows is what works.
#![doc = include_str!("../README.md")]

pub use d2vla_engine as engine;
pub use d2vla_kernels as kernels;

pub mod serve;

/// Points `XDG_RUNTIME_DIR` at `d2vla-xdg` under the temp directory
/// (created, mode 0700 as the XDG spec asks) when the environment names
/// none: Mesa's EGL, under wgpu's GL backend, complains without one. When
/// the directory cannot be made nothing is set (GL then complains on
/// stderr; Vulkan does not care).
///
/// The tool, the tests, the benches and the examples call it before they
/// open a [`kernels::Gpu`]. Call it early, while no other thread reads the
/// environment: it calls [`std::env::set_var`].
pub fn ensure_xdg_runtime_dir() {
    const VAR: &str = "XDG_RUNTIME_DIR";
    if std::env::var_os(VAR).is_some() {
        return;
    }
    let dir = std::env::temp_dir().join("d2vla-xdg");
    if std::fs::create_dir_all(&dir).is_err() {
        return;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        // Best effort: a directory another user made stays as it is.
        let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
    }
    std::env::set_var(VAR, dir);
}
