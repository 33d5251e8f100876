//! Scratch folders for the workspace's tests: all of one test process's files go under
//! `<temp>/smirk-test-<pid>/`, and the first call in a process removes the folders of test
//! processes that are no longer running, so reruns do not pile folders up until the disk is
//! full; at most the last run's stay.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// This process's scratch root, created (and stale roots swept) on first use.
fn root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let temp = std::env::temp_dir();
        sweep_stale(&temp);
        let d = temp.join(format!("smirk-test-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

/// Remove `smirk-test-<pid>` folders whose process has exited. Only where `/proc` says which
/// processes run (Linux); elsewhere nothing is removed.
fn sweep_stale(temp: &Path) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(temp) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(pid) = name
            .to_str()
            .and_then(|n| n.strip_prefix("smirk-test-"))
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A fresh, empty folder `name` under this process's scratch root.
pub fn dir(name: &str) -> PathBuf {
    let d = root().join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A path `name` under this process's scratch root (the root exists; the file does not yet).
pub fn file(name: &str) -> PathBuf {
    root().join(name)
}
