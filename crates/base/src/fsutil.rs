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

/// What kind of file this is, with an article, for error messages.
fn kind_of(m: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = m.file_type();
    if t.is_file() {
        "a file"
    } else if t.is_dir() {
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

/// Opens an input file, refusing anything that is not a regular file before opening it: a
/// device (`/dev/zero` reads until memory runs out) or a FIFO (opening one without a writer
/// blocks for ever) can never be a finite input. The error names the file and what it is.
pub fn open_input(path: &Path) -> Result<std::fs::File> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::Invalid(format!(
            "{}: is {}, not a file marvin can read",
            path.display(),
            kind_of(&meta)
        )));
    }
    std::fs::File::open(path).map_err(|e| Error::io(path, e))
}

/// Reads a whole input file opened by [`open_input`].
pub fn read_input(path: &Path) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut open_input(path)?, &mut bytes)
        .map_err(|e| Error::io(path, e))?;
    Ok(bytes)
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
/// sibling (`.<name>.partial-<pid>`), which replaces `out` whole when `write` succeeds. `out`
/// must pass [`check_output`] for `kind`, before the work and again before the swap, so only a
/// folder marvin wrote is ever replaced. When `write` fails, the partial folder replaces `out`
/// all the same if `keep_failed` says it is worth keeping (a run that wrote an `aborted`
/// summary, which is written last), and is removed otherwise; the error is returned either way.
/// A previous folder is untouched until the new one is finished; a killed writer leaves only
/// its partial folder, which the next writer removes.
pub fn write_folder<T>(
    out: &Path,
    kind: &FolderKind,
    write: impl FnOnce(&Path) -> Result<T>,
    keep_failed: impl FnOnce(&Path) -> bool,
) -> Result<T> {
    check_output(out, kind, &[])?;
    let out = &canonical_or_planned(out);
    let _lock = FolderLock::take(out)?;
    let (parent, name) = split_dir(out);
    remove_stale_siblings(parent, &name);
    let partial = parent.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&partial);
    std::fs::create_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
    let result = write(&partial);
    let keep = match &result {
        Ok(_) => true,
        Err(_) => keep_failed(&partial),
    };
    if !keep {
        let _ = std::fs::remove_dir_all(&partial);
        return result;
    }
    // What `out` holds may have changed while the work ran.
    if let Err(e) = check_output(out, kind, &[]).and_then(|_| swap_dir(&partial, out)) {
        // Out of the way of the next writer's clean-up: a finished result is never lost.
        let kept = parent.join(format!("{name}.unsaved-{}", std::process::id()));
        let kept = match std::fs::rename(&partial, &kept) {
            Ok(()) => kept,
            Err(_) => partial,
        };
        return Err(Error::Invalid(format!(
            "{e}; the new result is kept in {}",
            kept.display()
        )));
    }
    result
}

/// A kind of folder marvin writes: what marks a folder as one marvin wrote, and the names marvin
/// puts at its top level. [`check_output`] replaces or writes into an existing folder only when
/// it is of this kind and holds nothing else, so a mistyped `--out` can never destroy a user's
/// files.
#[derive(Debug, Clone, Copy)]
pub struct FolderKind {
    /// What the folder is, for messages ("a run result").
    pub what: &'static str,
    /// Entries of which at least one marks a non-empty folder as marvin's.
    pub markers: &'static [&'static str],
    /// Every name marvin writes at the folder's top level; `*` matches any run of characters.
    pub entries: &'static [&'static str],
}

impl FolderKind {
    fn allows(&self, name: &str) -> bool {
        // `write_atomic`'s temporaries, left by a writer killed between write and rename.
        (name.starts_with('.') && name.contains(".tmp"))
            || self.entries.iter().any(|p| glob_match(p, name))
    }
}

/// Whether `name` matches `pattern`, where `*` matches any run of characters.
fn glob_match(pattern: &str, name: &str) -> bool {
    match pattern.split_once('*') {
        None => pattern == name,
        Some((head, tail)) => {
            let Some(rest) = name.strip_prefix(head) else {
                return false;
            };
            if !tail.contains('*') {
                return rest.ends_with(tail);
            }
            (0..=rest.len())
                .filter(|&i| rest.is_char_boundary(i))
                .any(|i| glob_match(tail, &rest[i..]))
        }
    }
}

/// What an output folder held when [`check_output`] looked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Existing {
    /// Nothing is there yet.
    Absent,
    /// An empty folder.
    Empty,
    /// A folder of the kind asked for, holding only what marvin writes there.
    Ours,
}

/// Checks, before any work starts, that marvin may write the output folder `out` of `kind`:
/// it is absent, empty, or a folder of that kind that holds only what marvin writes there. It
/// refuses a path that is not a folder (a file, a symbolic link, a device), the root, a home
/// folder, the current folder or one above it, a mount point, a folder that holds one of the
/// command's `inputs` (the scenario, its network, the dataset), and a folder with anything
/// marvin did not write; each error is one line naming the path and the way out.
pub fn check_output(out: &Path, kind: &FolderKind, inputs: &[&Path]) -> Result<Existing> {
    if out.as_os_str().is_empty() {
        return Err(Error::Invalid("the output folder's name is empty".into()));
    }
    let meta = match std::fs::symlink_metadata(out) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            check_place(out, inputs)?;
            return Ok(Existing::Absent);
        }
        Err(e) => return Err(Error::io(out, e)),
    };
    if meta.file_type().is_symlink() {
        let target = std::fs::canonicalize(out)
            .map(|t| format!(" (to {})", t.display()))
            .unwrap_or_default();
        return Err(refuse(
            out,
            &format!("is a symbolic link{target}, which marvin does not replace"),
            "give the folder itself or a new path as the output",
        ));
    }
    if !meta.is_dir() {
        return Err(refuse(
            out,
            &format!("is {}, not a folder", kind_of(&meta)),
            "choose a new folder as the output",
        ));
    }
    check_place(out, inputs)?;
    let mut names = Vec::new();
    for e in std::fs::read_dir(out).map_err(|e| Error::io(out, e))? {
        let e = e.map_err(|e| Error::io(out, e))?;
        names.push(e.file_name().to_string_lossy().into_owned());
    }
    names.sort();
    if names.is_empty() {
        return Ok(Existing::Empty);
    }
    if let Some(foreign) = names.iter().find(|n| !kind.allows(n)) {
        return Err(refuse(
            out,
            &format!(
                "holds `{foreign}`, which marvin did not write; marvin writes only into a new or \
                 empty folder or {} folder it wrote itself",
                kind.what
            ),
            "choose a new folder as the output",
        ));
    }
    if !names
        .iter()
        .any(|n| kind.markers.iter().any(|m| glob_match(m, n)))
    {
        return Err(refuse(
            out,
            &format!(
                "is not {} folder (it has no {}); marvin writes only into a new or empty folder \
                 or one of its own of that kind",
                kind.what,
                kind.markers.join(" or ")
            ),
            "choose a new folder as the output",
        ));
    }
    Ok(Existing::Ours)
}

/// Where a folder of `kind` may be written at all, whatever it holds: never the root, a home
/// folder, the current folder or one above it, a mount point, or a folder holding an input.
fn check_place(out: &Path, inputs: &[&Path]) -> Result<()> {
    // An absent folder is judged by where it would be: its nearest existing ancestor.
    let canon = canonical_or_planned(out);
    let way_out = "choose a new folder as the output";
    if canon.parent().is_none() {
        return Err(refuse(out, "is the root folder", way_out));
    }
    if let Ok(cwd) = std::env::current_dir().and_then(std::fs::canonicalize) {
        if cwd == canon {
            return Err(refuse(out, "is the current folder", way_out));
        }
        if cwd.starts_with(&canon) {
            return Err(refuse(out, "holds the current folder", way_out));
        }
    }
    for home in home_folders() {
        if canon == home {
            return Err(refuse(out, "is a home folder", way_out));
        }
    }
    if is_mount_point(&canon) {
        return Err(refuse(out, "is a mount point", way_out));
    }
    for input in inputs {
        let input = canonical_or_planned(input);
        if input.starts_with(&canon) {
            return Err(refuse(
                out,
                &format!("holds {}, an input of this command", input.display()),
                way_out,
            ));
        }
    }
    Ok(())
}

/// `path` made absolute with its existing part resolved (symbolic links, `..`), so that two
/// spellings of one place compare equal whether or not the place exists yet.
fn canonical_or_planned(path: &Path) -> std::path::PathBuf {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .map(|c| c.join(path))
            .unwrap_or_else(|_| path.to_path_buf())
    };
    let mut missing = Vec::new();
    let mut cur = abs.as_path();
    loop {
        if let Ok(c) = std::fs::canonicalize(cur) {
            let mut out = c;
            for m in missing.iter().rev() {
                out.push(m);
            }
            return out;
        }
        match (cur.parent(), cur.file_name()) {
            (Some(p), Some(n)) => {
                missing.push(n.to_os_string());
                cur = p;
            }
            _ => return abs,
        }
    }
}

/// The user's home folder (`$HOME`) and every folder directly under `/home`.
fn home_folders() -> Vec<std::path::PathBuf> {
    let mut homes: Vec<std::path::PathBuf> = std::env::var_os("HOME")
        .filter(|h| !h.is_empty())
        .and_then(|h| std::fs::canonicalize(h).ok())
        .into_iter()
        .collect();
    if let Ok(entries) = std::fs::read_dir("/home") {
        homes.extend(
            entries
                .flatten()
                .filter_map(|e| std::fs::canonicalize(e.path()).ok()),
        );
    }
    homes
}

/// Whether `dir` (canonical) is a mount point: on another device than its parent.
fn is_mount_point(dir: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    let (Some(parent), Ok(m)) = (dir.parent(), std::fs::metadata(dir)) else {
        return false;
    };
    std::fs::metadata(parent).is_ok_and(|p| p.dev() != m.dev())
}

/// A one-line refusal naming the path, why, and the way out.
fn refuse(out: &Path, why: &str, way_out: &str) -> Error {
    let sep = if way_out.is_empty() { "" } else { "; " };
    Error::Invalid(format!(
        "refusing to write into {}: it {why}{sep}{way_out}",
        out.display()
    ))
}
