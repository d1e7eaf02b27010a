//! Atomic output folders: every folder the `tes` command writes (`tes run --out`, a DSEC
//! submission, `tes convert`'s package) is built in a hidden sibling `.NAME.partial-PID` and
//! renamed into place only when complete, so a reader never sees half an output.
//!
//! The staging folder is removed when the [`Staging`] is dropped without [`Staging::commit`]
//! (an error), on SIGINT / SIGTERM once [`install_interrupt_cleanup`] ran (the process then
//! exits 130 / 143 with one line on stderr), and, after SIGKILL or a power loss, by the next
//! [`Staging::new`] beside it: a `.*.partial-PID` folder whose process no longer exists is stale.

use std::path::{Path, PathBuf};
use std::sync::{RwLock, RwLockReadGuard};

#[derive(Debug, thiserror::Error)]
pub enum StagingError {
    #[error("{0} already exists; choose another output folder or remove it")]
    Exists(PathBuf),
    #[error("cannot create {out}: {file} is a file, not a folder")]
    ParentIsFile { out: PathBuf, file: PathBuf },
    #[error("{0} is not a folder path")]
    NoName(PathBuf),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0} appeared while the output was being written; the output was not moved there")]
    Appeared(PathBuf),
    #[error("cannot install the interrupt handler: {0}")]
    Signal(String),
}

pub type Result<T> = std::result::Result<T, StagingError>;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StagingError + '_ {
    move |source| StagingError::Io { path: path.to_path_buf(), source }
}

/// The staging folders alive in this process. Writers into a staging folder hold the read
/// side ([`Staging::hold`]); the interrupt handler takes the write side and never gives it
/// back, so no write lands in a folder after it was removed.
static LIVE: RwLock<Vec<PathBuf>> = RwLock::new(Vec::new());

const MARK: &str = ".partial-";

/// The staging name of `out`: `.NAME.partial-PID` beside it.
pub fn staging_path(out: &Path) -> Result<PathBuf> {
    let name = out.file_name().ok_or_else(|| StagingError::NoName(out.to_path_buf()))?;
    Ok(parent_of(out).join(format!(".{}{MARK}{}", name.to_string_lossy(), std::process::id())))
}

fn parent_of(out: &Path) -> PathBuf {
    match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Whether process `pid` exists (signal 0 probes without sending anything).
fn alive(pid: i32) -> bool {
    if pid <= 0 {
        return true; // not a real process id: never treat the folder as stale
    }
    // SAFETY: kill with signal 0 only checks that the process exists and may be signalled.
    let r = unsafe { libc::kill(pid, 0) };
    // EPERM: it exists but belongs to someone else.
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// The process id of a staging folder name `.X.partial-PID`, if it is one.
fn staging_pid(name: &str) -> Option<i32> {
    let rest = name.strip_prefix('.')?;
    let (_, pid) = rest.rsplit_once(MARK)?;
    if pid.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

/// Removes every staging folder in `parent` whose process no longer exists; returns the
/// folders removed. Symlinks and files with a staging name are left alone.
pub fn sweep_stale(parent: &Path) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(entries) = std::fs::read_dir(parent) else { return removed };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = staging_pid(&name) else { continue };
        if pid as u32 == std::process::id() || alive(pid) {
            continue;
        }
        let is_dir = e.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if is_dir && std::fs::remove_dir_all(e.path()).is_ok() {
            removed.push(e.path());
        }
    }
    removed
}

/// A staging folder beside `out`, renamed to `out` by [`Staging::commit`].
#[derive(Debug)]
pub struct Staging {
    dir: PathBuf,
    out: PathBuf,
    done: bool,
}

/// Keeps the interrupt handler from removing the staging folder while a file is written.
/// Nested holds in one thread are free (a second read lock while the handler waits for the
/// write side would deadlock).
pub struct Hold<'a>(#[allow(dead_code)] Option<RwLockReadGuard<'a, Vec<PathBuf>>>);

thread_local! {
    static HOLDS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

impl Drop for Hold<'_> {
    fn drop(&mut self) {
        HOLDS.with(|h| h.set(h.get() - 1));
    }
}

impl Staging {
    /// Starts an output that will appear at `out`, which must not exist. Stale staging folders
    /// of dead processes beside it are removed first.
    pub fn new(out: &Path) -> Result<Staging> {
        if out.symlink_metadata().is_ok() {
            return Err(StagingError::Exists(out.to_path_buf()));
        }
        let parent = parent_of(out);
        // A file on the way gives "File exists" / "Not a directory" from create_dir_all: name it.
        for a in parent.ancestors() {
            if a.as_os_str().is_empty() {
                break;
            }
            if let Ok(m) = a.metadata() {
                if !m.is_dir() {
                    return Err(StagingError::ParentIsFile { out: out.to_path_buf(), file: a.to_path_buf() });
                }
                break;
            }
        }
        std::fs::create_dir_all(&parent).map_err(io_err(&parent))?;
        let dir = staging_path(out)?;
        sweep_stale(&parent);
        let mut live = LIVE.write().unwrap_or_else(|e| e.into_inner());
        if dir.symlink_metadata().is_ok() {
            // Our own pid's leftover (an earlier process with the same id): not ours to keep.
            std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        }
        std::fs::create_dir(&dir).map_err(io_err(&dir))?;
        live.push(dir.clone());
        Ok(Staging { dir, out: out.to_path_buf(), done: false })
    }

    /// The staging folder: write everything here.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Where the output appears on commit.
    pub fn out(&self) -> &Path {
        &self.out
    }

    /// Hold while writing into the folder (an interrupt waits for the write, then removes it).
    pub fn hold(&self) -> Hold<'_> {
        let outer = HOLDS.with(|h| {
            h.set(h.get() + 1);
            h.get() == 1
        });
        Hold(outer.then(|| LIVE.read().unwrap_or_else(|e| e.into_inner())))
    }

    /// Moves the finished folder to `out`.
    pub fn commit(mut self) -> Result<()> {
        let mut live = LIVE.write().unwrap_or_else(|e| e.into_inner());
        if self.out.symlink_metadata().is_ok() {
            return Err(StagingError::Appeared(self.out.clone()));
        }
        std::fs::rename(&self.dir, &self.out).map_err(io_err(&self.out))?;
        live.retain(|d| d != &self.dir);
        self.done = true;
        Ok(())
    }
}

impl Staging {
    /// Moves the finished file `name` of the staging folder to `out` (an output that is one
    /// file, such as `tes voxelize`'s), then removes the folder with whatever else it held.
    pub fn commit_file(mut self, name: &str) -> Result<()> {
        let mut live = LIVE.write().unwrap_or_else(|e| e.into_inner());
        if self.out.symlink_metadata().is_ok() {
            return Err(StagingError::Appeared(self.out.clone()));
        }
        std::fs::rename(self.dir.join(name), &self.out).map_err(io_err(&self.out))?;
        let _ = std::fs::remove_dir_all(&self.dir);
        live.retain(|d| d != &self.dir);
        self.done = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let mut live = LIVE.write().unwrap_or_else(|e| e.into_inner());
            let _ = std::fs::remove_dir_all(&self.dir);
            live.retain(|d| d != &self.dir);
        }
    }
}

/// Makes SIGINT and SIGTERM remove every live staging folder, print one line and exit (130 for
/// SIGINT, 143 for SIGTERM). Call it first in `main`, before any thread starts: the signals
/// are blocked in the calling thread (and so in every thread it starts later) and taken by one
/// dedicated thread, where the cleanup runs as ordinary code.
pub fn install_interrupt_cleanup() -> Result<()> {
    // SAFETY: `set` is a plain sigset_t initialised by sigemptyset before use; the calls only
    // read and write it and the calling thread's signal mask.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        let r = libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
        if r != 0 {
            return Err(StagingError::Signal(std::io::Error::from_raw_os_error(r).to_string()));
        }
        set
    };
    std::thread::Builder::new()
        .name("tes-signals".into())
        .spawn(move || loop {
            let mut sig: libc::c_int = 0;
            // SAFETY: `set` is the initialised set above, `sig` a valid out pointer.
            if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
                continue;
            }
            on_signal(sig);
        })
        .map_err(|e| StagingError::Signal(e.to_string()))?;
    Ok(())
}

fn on_signal(sig: libc::c_int) -> ! {
    let name = if sig == libc::SIGINT { "SIGINT" } else { "SIGTERM" };
    // Waits for a write in progress; never released, so no later write starts.
    let live = LIVE.write().unwrap_or_else(|e| e.into_inner());
    let removed: Vec<String> = live
        .iter()
        .filter(|d| std::fs::remove_dir_all(d).is_ok() || !d.exists())
        .map(|d| d.display().to_string())
        .collect();
    if removed.is_empty() {
        eprintln!("interrupted ({name})");
    } else {
        eprintln!("interrupted ({name}): removed the unfinished output {}", removed.join(", "));
    }
    std::process::exit(128 + sig);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commit_file_moves_one_file_and_removes_the_folder() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("grids.npy");
        let s = Staging::new(&out).unwrap();
        let dir = s.dir().to_path_buf();
        std::fs::write(dir.join("main"), b"x").unwrap();
        std::fs::write(dir.join("scratch"), b"y").unwrap();
        s.commit_file("main").unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"x");
        assert!(!dir.exists());
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn commit_renames_and_drop_removes() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("out");
        let s = Staging::new(&out).unwrap();
        assert!(s.dir().file_name().unwrap().to_string_lossy().starts_with(".out.partial-"));
        std::fs::write(s.dir().join("a"), b"x").unwrap();
        s.commit().unwrap();
        assert_eq!(std::fs::read(out.join("a")).unwrap(), b"x");
        assert!(matches!(Staging::new(&out), Err(StagingError::Exists(_))));
        let other = d.path().join("other");
        let s = Staging::new(&other).unwrap();
        std::fs::write(s.dir().join("a"), b"x").unwrap();
        drop(s);
        let names: Vec<_> = std::fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("out")]);
        assert!(!LIVE.read().unwrap().iter().any(|p| p.starts_with(d.path())));
    }

    #[test]
    fn stale_folders_of_dead_processes_are_swept() {
        let d = tempfile::tempdir().unwrap();
        // A child that has exited: its pid is (for now) free.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let stale = d.path().join(format!(".x.partial-{dead}"));
        std::fs::create_dir(&stale).unwrap();
        std::fs::write(stale.join("000000.png"), b"half").unwrap();
        // A live process's folder (this one's parent shell is alive: use pid 1) stays.
        let live = d.path().join(".y.partial-1");
        std::fs::create_dir(&live).unwrap();
        // Not staging names: left alone.
        std::fs::create_dir(d.path().join(".z.partial-")).unwrap();
        std::fs::create_dir(d.path().join("w.partial-x")).unwrap();
        let s = Staging::new(&d.path().join("new")).unwrap();
        assert!(!stale.exists());
        assert!(live.exists() && d.path().join(".z.partial-").exists() && d.path().join("w.partial-x").exists());
        drop(s);
    }

    #[test]
    fn a_file_on_the_way_is_named() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("f"), b"").unwrap();
        let e = Staging::new(&d.path().join("f").join("out")).unwrap_err();
        assert!(matches!(&e, StagingError::ParentIsFile { file, .. } if file.ends_with("f")), "{e}");
        assert!(matches!(Staging::new(&d.path().join("f")), Err(StagingError::Exists(_))));
    }

    /// The blocked-signal mask (`SigBlk` of /proc/self/status, hex) of a child started here.
    fn child_sigblk() -> u64 {
        let out = std::process::Command::new("sh").args(["-c", "grep SigBlk /proc/self/status"]).output().unwrap();
        let text = String::from_utf8(out.stdout).unwrap();
        u64::from_str_radix(text.trim().trim_start_matches("SigBlk:").trim(), 16).unwrap()
    }

    /// A child process (`tes bench`'s Python) must still get Ctrl-C although every `tes` thread
    /// blocks SIGINT / SIGTERM: std's spawn resets the mask in the child. Checked, since the
    /// interrupt design relies on it.
    #[test]
    fn children_start_with_the_signals_unblocked() {
        // SAFETY: a local, initialised sigset_t; changes only this test thread's mask.
        unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            libc::sigaddset(&mut set, libc::SIGINT);
            libc::sigaddset(&mut set, libc::SIGTERM);
            assert_eq!(libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()), 0);
            let mut now: libc::sigset_t = std::mem::zeroed();
            libc::pthread_sigmask(libc::SIG_BLOCK, std::ptr::null(), &mut now);
            assert_eq!(libc::sigismember(&now, libc::SIGINT), 1, "blocked here");
        }
        let bits = (1u64 << (libc::SIGINT - 1)) | (1u64 << (libc::SIGTERM - 1));
        assert_eq!(child_sigblk() & bits, 0, "the child starts with SIGINT and SIGTERM unblocked");
    }

    #[test]
    fn staging_names_parse() {
        assert_eq!(staging_pid(".out.partial-123"), Some(123));
        assert_eq!(staging_pid(".a.partial-b.partial-7"), Some(7));
        assert_eq!(staging_pid("out.partial-123"), None);
        assert_eq!(staging_pid(".out.partial-12x"), None);
        assert_eq!(staging_pid(".out.partial-"), None);
    }
}
