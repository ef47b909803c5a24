//! Atomic writes: content goes to a temporary file beside its target and is renamed into place
//! only once complete, so readers and resumed jobs never see a partial file, and a failed or
//! abandoned write leaves the previous file as it was and no temporary behind.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::FormatError;

/// Writes `bytes` to `path` atomically, synced to disk before the rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FormatError> {
    let mut file = AtomicFile::create(path)?;
    file.write_all(bytes)?;
    file.commit()
}

/// A file written piece by piece (a streamed export, say) that appears at its path only on
/// [`AtomicFile::commit`]. Dropped uncommitted (an error part-way, a panic), it removes its
/// temporary file. Errors name the target path, which is the one the user asked for.
pub struct AtomicFile {
    out: std::io::BufWriter<std::fs::File>,
    tmp: PathBuf,
    path: PathBuf,
    committed: bool,
}

impl AtomicFile {
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        let tmp = temporary_beside(path);
        let file = std::fs::File::create(&tmp).map_err(|e| FormatError::io_write(path, e))?;
        Ok(AtomicFile { out: std::io::BufWriter::new(file), tmp, path: path.to_owned(), committed: false })
    }

    pub fn write_all(&mut self, bytes: &[u8]) -> Result<(), FormatError> {
        self.out.write_all(bytes).map_err(|e| FormatError::io_write(&self.path, e))
    }

    /// Flushes, syncs to disk and renames the temporary into place.
    pub fn commit(mut self) -> Result<(), FormatError> {
        self.out.flush().and_then(|()| self.out.get_ref().sync_all()).map_err(|e| FormatError::io_write(&self.path, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| FormatError::io_write(&self.path, e))?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Lets `write` produce `path`'s content in a temporary file of the same folder, then renames
/// it into place. For writers that only take a path (an optimizer's `save`, say); the
/// temporary file is removed when `write` or the rename fails.
pub fn persist_atomic<E: From<FormatError>>(path: &Path, write: impl FnOnce(&Path) -> Result<(), E>) -> Result<(), E> {
    let tmp = temporary_beside(path);
    let result = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(|e| FormatError::io_write(path, e).into()));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// `DIR/.NAME.tmpPID` for `DIR/NAME`: hidden, in the same folder (a rename within one file
/// system is atomic) and per process (two jobs writing the same file do not share it).
fn temporary_beside(path: &Path) -> PathBuf {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.join(format!(".{name}.tmp{}", std::process::id()))
}
