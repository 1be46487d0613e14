//! Durable file writes and the writer's lock.

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

use super::error::{Result, StoreError};

/// Writes `parts` to `path.tmp`, optionally fsyncs, then renames it to `path`, so a reader
/// (or a crash) sees either no file or the whole file. Returns the xxh3-64 of the bytes.
pub fn write_atomic(path: &Path, parts: &[&[u8]], fsync: bool) -> Result<u64> {
    let tmp = tmp_path(path);
    let mut f = File::create(&tmp).map_err(|e| StoreError::io(&tmp, "create", e))?;
    let mut hasher = xxhash_rust::xxh3::Xxh3Default::new();
    for p in parts {
        hasher.update(p);
        f.write_all(p)
            .map_err(|e| StoreError::io(&tmp, "write", e))?;
    }
    if fsync {
        f.sync_all().map_err(|e| StoreError::io(&tmp, "fsync", e))?;
    }
    drop(f);
    fs::rename(&tmp, path).map_err(|e| StoreError::io(path, "rename into place", e))?;
    Ok(hasher.digest())
}

pub fn tmp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// Makes a rename in `dir` durable.
pub fn fsync_dir(dir: &Path) -> Result<()> {
    let f = File::open(dir).map_err(|e| StoreError::io(dir, "open directory", e))?;
    f.sync_all()
        .map_err(|e| StoreError::io(dir, "fsync directory", e))
}

/// What a non-regular file is, for the message; `None` for a regular file.
pub fn irregular_kind(ft: fs::FileType) -> Option<&'static str> {
    if ft.is_file() {
        None
    } else if ft.is_dir() {
        Some("directory")
    } else if ft.is_fifo() {
        Some("FIFO (named pipe)")
    } else if ft.is_socket() {
        Some("socket")
    } else if ft.is_char_device() || ft.is_block_device() {
        Some("device")
    } else {
        Some("special file")
    }
}

/// Opens a file the store lists for reading, refusing anything but a regular file. The open
/// is non-blocking, so a FIFO swapped in after a check cannot hang it (reading a regular
/// file ignores the flag); the type is then checked on the open descriptor itself.
pub fn open_regular(path: &Path) -> Result<File> {
    let file = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| StoreError::io(path, "open", e))?;
    let ft = file
        .metadata()
        .map_err(|e| StoreError::io(path, "stat", e))?
        .file_type();
    if let Some(kind) = irregular_kind(ft) {
        return Err(StoreError::NotRegularFile {
            path: path.into(),
            kind,
        });
    }
    Ok(file)
}

/// xxh3-64 (seed 0) and length of a whole file, read with plain reads: unlike an mmap, a file that shrinks under
/// us gives a short read, not a SIGBUS.
pub fn hash_file(path: &Path) -> Result<(u64, u64)> {
    let mut f = open_regular(path)?;
    let mut hasher = xxhash_rust::xxh3::Xxh3Default::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f
            .read(&mut buf)
            .map_err(|e| StoreError::io(path, "read", e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        total += n as u64;
    }
    Ok((hasher.digest(), total))
}

/// An exclusive `flock` on the writer's lock file. The kernel drops it when the process dies,
/// so a killed writer never leaves a stale lock behind.
pub struct WriterLock {
    _file: File,
}

impl WriterLock {
    pub fn acquire(root: &Path, lock: &Path) -> Result<WriterLock> {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(lock)
            .map_err(|e| StoreError::io(lock, "create lock file", e))?;
        // SAFETY: flock only reads the descriptor, which `file` keeps open for the call.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut pid = String::new();
                let _ = file.read_to_string(&mut pid);
                let pid = if pid.trim().is_empty() {
                    "unknown".into()
                } else {
                    pid.trim().to_string()
                };
                return Err(StoreError::Locked {
                    path: root.into(),
                    lock: lock.into(),
                    pid,
                });
            }
            return Err(StoreError::io(lock, "lock", err));
        }
        // Only for the message a second writer prints; the flock is what excludes.
        let _ = file.set_len(0);
        let _ = file.seek(SeekFrom::Start(0));
        let _ = write!(file, "{}", std::process::id());
        Ok(WriterLock { _file: file })
    }
}
