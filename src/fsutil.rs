//! File-system helpers shared by every writer.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// Writes a file atomically: a temporary sibling first, then a rename, so a crash never leaves
/// half a file where a finished one is expected.
///
/// Only regular files are replaced. `-` writes to standard output; a symbolic link is written
/// through (its target is replaced atomically and the link stays); a FIFO, a device or a socket
/// is refused with an error naming it, never replaced by a regular file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if path.as_os_str() == "-" {
        let mut out = std::io::stdout().lock();
        return out
            .write_all(bytes)
            .and_then(|_| out.flush())
            .map_err(|e| Error::io(path, e));
    }
    let target = match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => {
            let resolved = std::fs::canonicalize(path).map_err(|e| Error::io(path, e))?;
            return write_atomic(&resolved, bytes);
        }
        Ok(m) if !m.is_file() => {
            return Err(Error::Invalid(format!(
                "{}: is not a regular file ({}); refusing to replace it",
                path.display(),
                kind_of(&m)
            )))
        }
        _ => path,
    };
    let (dir, name) = split_dir(target);
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    // Unique per writer, threads of one process included: two writers of the same file (two
    // training runs building one IL cache) must not share a temporary, or one renames the
    // other's half-written file away.
    static WRITERS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let k = WRITERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp{}-{k}", std::process::id()));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(&tmp, e));
    }
    std::fs::rename(&tmp, target).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(target, e)
    })
}

/// What kind of non-regular file this is, for error messages.
fn kind_of(m: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = m.file_type();
    if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() || t.is_block_device() {
        "a device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Replaces the folder `dst` by the complete folder `src` (a sibling of it): `dst` is renamed
/// aside first, so a crash leaves either the old folder, or the new one with the old beside
/// it as `.<name>.old-<pid>` (removed by the next writer), never a mix of the two.
pub fn swap_dir(src: &Path, dst: &Path) -> Result<()> {
    let (parent, name) = split_dir(dst);
    let old = parent.join(format!(".{name}.old-{}", std::process::id()));
    let had_old = match std::fs::symlink_metadata(dst) {
        Ok(m) if m.is_dir() => {
            std::fs::rename(dst, &old).map_err(|e| Error::io(dst, e))?;
            true
        }
        Ok(_) => {
            return Err(Error::Invalid(format!(
                "{}: exists and is not a folder; refusing to replace it",
                dst.display()
            )))
        }
        Err(_) => false,
    };
    std::fs::rename(src, dst).map_err(|e| Error::io(dst, e))?;
    if had_old {
        std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
    }
    Ok(())
}

/// Removes the hidden siblings of folder `name` in `dir` that a writer which is no longer
/// running left behind: its partial folder (`.<name>.partial-<pid>`, [`write_folder`]) and the
/// old folder [`swap_dir`] had set aside (`.<name>.old-<pid>`). Best effort: what cannot be
/// removed stays.
fn remove_stale_siblings(dir: &Path, name: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let prefixes = [format!(".{name}.partial-"), format!(".{name}.old-")];
    for e in entries.flatten() {
        let entry = e.file_name().to_string_lossy().into_owned();
        let pid = prefixes
            .iter()
            .find_map(|p| entry.strip_prefix(p.as_str()))
            .and_then(|rest| rest.parse::<i32>().ok());
        if let Some(pid) = pid {
            if !process_alive(pid) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

/// Whether a process with this pid exists (signal 0 probes without sending anything).
pub fn process_alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 performs only the existence and permission check.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Reads a whole input file, refusing anything that is not a regular file before opening it:
/// a device (`/dev/zero` reads until memory runs out) or a FIFO (opening one without a writer
/// blocks for ever) can never be a finite input. The error names the file and what it is.
pub fn read_input(path: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::Invalid(format!(
            "{}: is {}, not a file marvin can read",
            path.display(),
            kind_of(&meta)
        )));
    }
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// [`read_input`] as UTF-8 text.
pub fn read_input_text(path: &Path) -> Result<String> {
    String::from_utf8(read_input(path)?).map_err(|e| {
        Error::Invalid(format!(
            "{}: not UTF-8 text (byte {})",
            path.display(),
            e.utf8_error().valid_up_to()
        ))
    })
}

/// CRC-32 of some bytes, as `crc32:<8 hex digits>` (a dataset manifest's per-file checksums,
/// and what resumable work records of the files it read).
pub fn checksum(bytes: &[u8]) -> String {
    format!("crc32:{:08x}", crc32fast::hash(bytes))
}

/// [`checksum`] of a whole input file ([`read_input`]).
pub fn file_checksum(path: &Path) -> Result<String> {
    Ok(checksum(&read_input(path)?))
}

/// A lock on an output folder: `.<name>.lock` beside it holds the owner's pid. Dropping the
/// guard releases it; a lock whose owner is no longer running is taken over.
#[derive(Debug)]
pub struct FolderLock {
    path: std::path::PathBuf,
}

impl FolderLock {
    /// The pid of the running process that holds the lock on `dir`, if one does.
    pub fn holder(dir: &Path) -> Option<i32> {
        let (parent, name) = split_dir(dir);
        std::fs::read_to_string(parent.join(format!(".{name}.lock")))
            .ok()
            .and_then(|s| s.trim().parse::<i32>().ok())
            .filter(|&pid| process_alive(pid))
    }

    /// Takes the lock on `dir`, or fails naming the process that holds it.
    pub fn take(dir: &Path) -> Result<Self> {
        let (parent, name) = split_dir(dir);
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        let path = parent.join(format!(".{name}.lock"));
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    f.write_all(std::process::id().to_string().as_bytes())
                        .map_err(|e| Error::io(&path, e))?;
                    return Ok(FolderLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let owner = std::fs::read_to_string(&path)
                        .ok()
                        .and_then(|s| s.trim().parse::<i32>().ok());
                    match owner {
                        Some(pid) if process_alive(pid) => {
                            return Err(Error::Invalid(format!(
                                "{}: another marvin (pid {pid}) is writing this folder; wait \
                                 for it or choose another --out (lock {})",
                                dir.display(),
                                path.display()
                            )))
                        }
                        // Its owner died (or never wrote its pid): stale, take it over.
                        _ => {
                            let _ = std::fs::remove_file(&path);
                        }
                    }
                }
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Err(Error::Invalid(format!(
            "{}: cannot take the lock {}",
            dir.display(),
            path.display()
        )))
    }
}

impl Drop for FolderLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The parent folder (`.` for a bare name) and the file name of `dir`.
fn split_dir(dir: &Path) -> (&Path, String) {
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    (parent, name)
}

/// Writes a folder safely: under a [`FolderLock`] on `out`, `write` fills a fresh hidden
/// sibling (`.<name>.partial-<pid>`), which replaces `out` whole when `write` succeeds. When it
/// fails, the partial folder replaces `out` all the same if `keep_failed` says it is worth
/// keeping (a run that wrote an `aborted` summary), and is removed otherwise; the error is
/// returned either way. A previous folder is untouched until the new one is finished; a killed
/// writer leaves only its partial folder, which the next writer removes.
pub fn write_folder<T>(
    out: &Path,
    write: impl FnOnce(&Path) -> Result<T>,
    keep_failed: impl FnOnce(&Path) -> bool,
) -> Result<T> {
    if out.file_name().is_none() {
        return Err(Error::Invalid(format!(
            "{}: not a folder name to write into",
            out.display()
        )));
    }
    let _lock = FolderLock::take(out)?;
    let (parent, name) = split_dir(out);
    remove_stale_siblings(parent, &name);
    let partial = parent.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&partial);
    std::fs::create_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
    match write(&partial) {
        Ok(v) => {
            swap_dir(&partial, out)?;
            Ok(v)
        }
        Err(e) => {
            if keep_failed(&partial) {
                swap_dir(&partial, out)?;
            } else {
                let _ = std::fs::remove_dir_all(&partial);
            }
            Err(e)
        }
    }
}
