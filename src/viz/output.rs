//! Output files that appear whole or not at all.
//!
//! [`check`] runs before any work, so a bad path fails at once. [`PendingFile`] is a temp file
//! next to the destination: written at leisure (an MCAP file streams into it), then fsynced and
//! renamed onto the destination by [`PendingFile::commit`]; dropped without a commit, it is
//! removed. [`write()`] does the same for bytes already in memory.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

/// Fails unless `path` can be created: its folder exists and it is not itself a folder.
pub fn check(path: &Path) -> anyhow::Result<()> {
    let dir = folder(path);
    if !dir.is_dir() {
        bail!("cannot write `{}`: the folder `{}` does not exist", path.display(), dir.display());
    }
    if path.is_dir() {
        bail!("cannot write `{}`: it is a folder; give a file name", path.display());
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let (pending, mut w) = PendingFile::create(path)?;
    w.write_all(bytes).with_context(|| format!("cannot write `{}`", path.display()))?;
    pending.commit(w)
}

/// The folder `path` is in (`.` for a bare file name).
pub fn folder(path: &Path) -> &Path {
    path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// A temp file that becomes `path` on [`commit`](Self::commit). See the module docs.
#[derive(Debug)]
pub struct PendingFile {
    path: PathBuf,
    tmp: PathBuf,
    committed: bool,
}

impl PendingFile {
    /// Creates the temp file (`.<name>.<pid>.tmp` in `path`'s folder) and a writer into it.
    pub fn create(path: &Path) -> anyhow::Result<(Self, BufWriter<File>)> {
        check(path)?;
        let name = path.file_name().context("an output path needs a file name")?;
        let tmp = folder(path).join(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
        let file = File::create(&tmp).with_context(|| format!("cannot create `{}`", tmp.display()))?;
        Ok((Self { path: path.to_path_buf(), tmp, committed: false }, BufWriter::new(file)))
    }

    /// Flushes and fsyncs `w` (the writer [`create`](Self::create) returned) and renames the
    /// temp file onto the destination.
    pub fn commit(mut self, w: BufWriter<File>) -> anyhow::Result<()> {
        let context = || format!("cannot write `{}`", self.path.display());
        let file = w.into_inner().map_err(|e| e.into_error()).with_context(context)?;
        file.sync_all().with_context(context)?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).with_context(context)?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for PendingFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dropped_pending_file_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        let (pending, mut w) = PendingFile::create(&path).unwrap();
        w.write_all(b"half").unwrap();
        drop((pending, w));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn a_committed_file_replaces_the_destination() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        std::fs::write(&path, b"old").unwrap();
        write(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
