//! The `shm` transport's memory-mapped file, and the removal of files left by hosts that died.

use crate::error::{Result, TriageError};
use std::path::{Path, PathBuf};

/// The memory-mapped file of the `shm` transport: `n x act` actions, then `n x obs`
/// observations, `n` cube heights and `n` success flags, all f32. The host sizes it at each
/// reset; the pipes order every access (one side writes before the frame that hands it over).
pub(super) struct SharedFile {
    pub(super) path: PathBuf,
    pub(super) file: std::fs::File,
    pub(super) map: Option<memmap2::MmapMut>,
}

impl SharedFile {
    pub(super) fn create() -> Result<Self> {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let dir = shared_dir();
        let ns = pid_namespace();
        remove_stale_shared_files(&dir, ns);
        let path = dir.join(format!("triage-ns{ns}-{}-{}.f32", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed)));
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|reason| TriageError::Io { path: path.display().to_string(), reason })?;
        Ok(SharedFile { path, file, map: None })
    }

    /// Grows the file to at least `bytes` and maps it.
    pub(super) fn ensure(&mut self, bytes: usize) -> Result<()> {
        if self.map.as_ref().is_some_and(|m| m.len() >= bytes) {
            return Ok(());
        }
        let io = |reason| TriageError::Io { path: self.path.display().to_string(), reason };
        self.map = None;
        self.file.set_len(bytes as u64).map_err(io)?;
        // SAFETY: the file is this process's own (created above, removed on drop); the worker
        // writes it only between a STEP_SHM frame and its reply, while the host does not read it.
        let map = unsafe { memmap2::MmapMut::map_mut(&self.file) }.map_err(io)?;
        self.map = Some(map);
        Ok(())
    }

    pub(super) fn bytes(&self) -> &[u8] {
        self.map.as_deref().unwrap_or(&[])
    }

    pub(super) fn write_f32s(&mut self, offset: usize, v: &[f32]) -> Result<()> {
        let len = self.bytes().len();
        let dst = self.map.as_deref_mut().and_then(|m| m.get_mut(offset..offset + 4 * v.len()));
        match dst {
            Some(d) => {
                d.copy_from_slice(bytemuck::cast_slice(v));
                Ok(())
            }
            None => Err(TriageError::Worker(format!("shared file of {len} bytes too small for {} values at {offset}", v.len()))),
        }
    }
}

/// Where the shared files go: /dev/shm (memory) where it exists, else the temporary folder.
pub fn shared_dir() -> PathBuf {
    if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    }
}

/// This process's pid namespace (the inode `/proc/self/ns/pid` names; 0 where there is none):
/// a pid is only meaningful within it.
fn pid_namespace() -> u64 {
    std::fs::read_link("/proc/self/ns/pid")
        .ok()
        .and_then(|l| l.to_str().and_then(|s| s.strip_prefix("pid:[")).and_then(|s| s.strip_suffix(']')).and_then(|s| s.parse().ok()))
        .unwrap_or(0)
}

/// The namespace and pid of the host that made a shared file, from its name:
/// `triage-ns<namespace>-<pid>-<k>.f32`, or `triage-<pid>-<k>.f32` as earlier versions named it
/// (namespace unknown: None).
fn shared_file_owner(name: &str) -> Option<(Option<u64>, u32)> {
    let rest = name.strip_prefix("triage-")?.strip_suffix(".f32")?;
    let mut parts = rest.split('-');
    let first = parts.next()?;
    match first.strip_prefix("ns") {
        Some(ns) => Some((Some(ns.parse().ok()?), parts.next()?.parse().ok()?)),
        None => Some((None, first.parse().ok()?)),
    }
}

/// Removes the shared files of hosts that are gone (killed before they could remove their
/// own): those whose pid no longer exists in this process's pid namespace `ours` (Linux, where
/// /proc says so). Files of hosts in another pid namespace sharing the folder (containers) are
/// left alone, as their pids cannot be checked from here.
fn remove_stale_shared_files(dir: &Path, ours: u64) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let Some((ns, pid)) = e.file_name().to_str().and_then(shared_file_owner) else { continue };
        if ns.is_none_or(|ns| ns == ours) && !Path::new("/proc").join(pid.to_string()).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

impl Drop for SharedFile {
    fn drop(&mut self) {
        self.map = None;
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_file_names_give_their_owner() {
        assert_eq!(shared_file_owner("triage-ns4026531836-1234-0.f32"), Some((Some(4026531836), 1234)));
        assert_eq!(shared_file_owner("triage-99-3.f32"), Some((None, 99)));
        assert_eq!(shared_file_owner("triage-nsx-99-3.f32"), None);
        assert_eq!(shared_file_owner("other-99-3.f32"), None);
        assert_eq!(shared_file_owner("triage-99-3.bin"), None);
    }
}
