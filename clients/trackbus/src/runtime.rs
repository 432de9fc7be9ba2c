//! Where `trackbus up` keeps its files: logs, and the demo lab.

use std::path::PathBuf;

/// Where [`dir`] is, without creating it.
pub fn path(bus: &str) -> PathBuf {
    base().join(bus)
}

fn base() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR") {
        Some(d) if !d.is_empty() => PathBuf::from(d).join("trackbus"),
        _ => {
            // SAFETY: getuid cannot fail.
            let uid = unsafe { libc::getuid() };
            std::env::temp_dir().join(format!("trackbus-{uid}"))
        }
    }
}

/// `$XDG_RUNTIME_DIR/trackbus/<bus>`, else `<tmp>/trackbus-<uid>/<bus>`;
/// created owner-only.
pub fn dir(bus: &str) -> std::io::Result<PathBuf> {
    let base = base();
    let dir = base.join(bus);
    std::fs::create_dir_all(dir.join("logs"))?;
    use std::os::unix::fs::PermissionsExt;
    let _ = std::fs::set_permissions(&base, std::fs::Permissions::from_mode(0o700));
    Ok(dir)
}
