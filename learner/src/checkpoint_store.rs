//! Checkpoint generations on disk: the newest at a fixed name (`<stem>.safetensors`, what users
//! and scripts open), the `keep - 1` before it as `<stem>.<generation>.safetensors`; loading
//! takes the newest file that decodes and passes its checksum, and says so when it falls back.
//!
//! A save never leaves a moment without a good file: the bytes go to `<stem>.tmp` (written,
//! synced), the current newest is hard-linked to the next generation number, and the temporary
//! file is renamed over the fixed name; then the directory is synced and old generations pruned.
//! A crash anywhere in that leaves either the old newest or the new one in place, and a torn
//! `.tmp` that nothing reads. A file that fails to load is renamed to `*.corrupt` once an older
//! one has loaded (kept for a person to look at, never loaded or counted again).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};

/// Pause this many milliseconds halfway through writing a checkpoint's temporary file (a fault
/// injection point, so a test can kill the process mid-write; unset in normal use).
pub const PAUSE_MID_WRITE_ENV: &str = "CRL_FAULT_PAUSE_MID_CHECKPOINT_MS";

/// Where one run keeps its checkpoints.
#[derive(Debug, Clone)]
pub struct CheckpointStore {
    dir: PathBuf,
    stem: String,
    keep: usize,
}

impl CheckpointStore {
    /// Checkpoints named `<stem>...` in `dir`, keeping the newest `keep` (at least 1).
    pub fn new(dir: &Path, stem: &str, keep: usize) -> Self {
        Self { dir: dir.to_path_buf(), stem: stem.to_string(), keep: keep.max(1) }
    }

    /// The newest checkpoint's fixed path.
    pub fn newest_path(&self) -> PathBuf {
        self.dir.join(format!("{}.safetensors", self.stem))
    }

    fn generation_path(&self, g: u64) -> PathBuf {
        self.dir.join(format!("{}.{g}.safetensors", self.stem))
    }

    /// Older generations on disk, newest first.
    fn generations(&self) -> Vec<(u64, PathBuf)> {
        let prefix = format!("{}.", self.stem);
        let mut out: Vec<(u64, PathBuf)> = std::fs::read_dir(&self.dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let g = name.strip_prefix(&prefix)?.strip_suffix(".safetensors")?.parse().ok()?;
                Some((g, e.path()))
            })
            .collect();
        out.sort_by_key(|g| std::cmp::Reverse(g.0));
        out
    }

    /// Whether there is anything to resume from.
    pub fn exists(&self) -> bool {
        self.newest_path().exists() || !self.generations().is_empty()
    }

    /// Every file a load would try, newest first.
    pub fn candidates(&self) -> Vec<PathBuf> {
        let newest = self.newest_path();
        let mut out: Vec<PathBuf> = newest.exists().then_some(newest).into_iter().collect();
        out.extend(self.generations().into_iter().map(|(_, p)| p));
        out
    }

    /// Saves `bytes` as the newest checkpoint, keeping the previous ones up to `keep`.
    pub fn save(&self, bytes: &[u8]) -> Result<PathBuf> {
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let tmp = self.dir.join(format!("{}.tmp", self.stem));
        write_synced(bytes, &tmp)?;
        let newest = self.newest_path();
        if self.keep > 1 && newest.exists() {
            let next = self.generations().first().map_or(1, |g| g.0 + 1);
            let old = self.generation_path(next);
            // A hard link keeps the fixed name in place until the rename below replaces it.
            // Where links are not supported, a synced copy renamed into place (never torn).
            if std::fs::hard_link(&newest, &old).is_err() {
                let copying = old.with_extension("copying");
                std::fs::copy(&newest, &copying).with_context(|| format!("cannot keep {} as {}", newest.display(), old.display()))?;
                std::fs::File::open(&copying)?.sync_all()?;
                std::fs::rename(&copying, &old)?;
            }
        }
        std::fs::rename(&tmp, &newest).with_context(|| format!("cannot move checkpoint into {}", newest.display()))?;
        sync_dir(&self.dir);
        for (_, p) in self.generations().into_iter().skip(self.keep - 1) {
            let _ = std::fs::remove_file(p);
        }
        Ok(newest)
    }

    /// Loads the newest checkpoint that `decode` accepts. A file it refuses is logged, renamed
    /// to `*.corrupt` once an older one loads; a file that cannot be read at all (permissions,
    /// an I/O error) stops the load instead, since its content may be fine; `Ok(None)` when there are none at all, an
    /// error naming every refusal when none is usable.
    pub fn load_newest<T>(&self, decode: impl Fn(&[u8]) -> Result<T>) -> Result<Option<(T, PathBuf)>> {
        let mut refused: Vec<(PathBuf, String)> = Vec::new();
        for path in self.candidates() {
            let bytes = std::fs::read(&path).with_context(|| format!("cannot read the checkpoint {}", path.display()))?;
            match decode(&bytes) {
                Ok(t) => {
                    // Only with a good one found are the bad ones set aside: were none usable,
                    // a restart must not quietly begin a new run over them.
                    for (bad, _) in &refused {
                        let aside = corrupt_name(bad);
                        let _ = std::fs::rename(bad, &aside);
                        eprintln!("crl: moved the unusable checkpoint {} to {}", bad.display(), aside.display());
                    }
                    if !refused.is_empty() {
                        tracing::warn!(path = %path.display(), "fell back to an older checkpoint");
                        eprintln!("crl: fell back to the older checkpoint {}", path.display());
                    }
                    return Ok(Some((t, path)));
                }
                Err(e) => {
                    tracing::error!(path = %path.display(), error = %format!("{e:#}"), "checkpoint unusable");
                    eprintln!("crl: checkpoint {} is unusable ({e:#}); trying an older one", path.display());
                    refused.push((path, format!("{e:#}")));
                }
            }
        }
        if refused.is_empty() {
            return Ok(None);
        }
        let list: Vec<String> = refused.iter().map(|(p, e)| format!("{}: {e}", p.display())).collect();
        Err(anyhow!("no usable checkpoint in {} (the files are left as they are):\n  {}", self.dir.display(), list.join("\n  ")))
    }
}

/// Where an unusable checkpoint is set aside: `<file>.corrupt`, or `<file>.corrupt.N` when that
/// is taken (an earlier one is never overwritten).
fn corrupt_name(path: &Path) -> PathBuf {
    let first = path.with_extension("safetensors.corrupt");
    (1..)
        .map(|n| if n == 1 { first.clone() } else { path.with_extension(format!("safetensors.corrupt.{n}")) })
        .find(|p| !p.exists())
        .unwrap_or(first)
}

/// Writes and syncs `bytes` to `path` (pausing halfway when the fault-injection variable asks).
fn write_synced(bytes: &[u8], path: &Path) -> Result<()> {
    let mut f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let pause = std::env::var(PAUSE_MID_WRITE_ENV).ok().and_then(|v| v.parse::<u64>().ok());
    match pause {
        Some(ms) => {
            let (a, b) = bytes.split_at(bytes.len() / 2);
            f.write_all(a)?;
            f.sync_all()?;
            eprintln!("crl: fault injection: pausing {ms} ms halfway through {}", path.display());
            std::thread::sleep(std::time::Duration::from_millis(ms));
            f.write_all(b)?;
        }
        None => f.write_all(bytes)?,
    }
    f.sync_all().with_context(|| format!("cannot sync {}", path.display()))?;
    Ok(())
}

/// Makes the renames durable (best effort: not every platform can open a directory).
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(b: &[u8]) -> Result<String> {
        let s = String::from_utf8(b.to_vec())?;
        s.strip_prefix("ok:").map(str::to_string).ok_or_else(|| anyhow!("checksum mismatch"))
    }

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("crl-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn saving_keeps_the_newest_k_and_loading_takes_the_newest() {
        let dir = tmpdir("keep");
        let store = CheckpointStore::new(&dir, "ck", 3);
        assert!(store.load_newest(decode).unwrap().is_none());
        for i in 0..5 {
            store.save(format!("ok:{i}").as_bytes()).unwrap();
        }
        let files = store.candidates();
        assert_eq!(files.len(), 3, "{files:?}");
        let contents: Vec<String> = files.iter().map(|p| decode(&std::fs::read(p).unwrap()).unwrap()).collect();
        assert_eq!(contents, ["4", "3", "2"]);
        assert_eq!(store.load_newest(decode).unwrap().unwrap().0, "4");
        assert!(!dir.join("ck.tmp").exists());
    }

    #[test]
    fn a_corrupt_newest_is_set_aside_and_the_previous_one_loaded() {
        let dir = tmpdir("fallback");
        let store = CheckpointStore::new(&dir, "ck", 3);
        store.save(b"ok:old").unwrap();
        store.save(b"ok:new").unwrap();
        std::fs::write(store.newest_path(), b"torn").unwrap();
        let (got, path) = store.load_newest(decode).unwrap().unwrap();
        assert_eq!(got, "old");
        assert_eq!(path, dir.join("ck.1.safetensors"));
        assert_eq!(std::fs::read(dir.join("ck.safetensors.corrupt")).unwrap(), b"torn", "the bad file is kept aside");
        // The next save starts from the good generation; the corrupt one is never counted.
        store.save(b"ok:next").unwrap();
        assert_eq!(store.load_newest(decode).unwrap().unwrap().0, "next");
        // A second corrupt newest does not overwrite the first one set aside.
        std::fs::write(store.newest_path(), b"torn again").unwrap();
        assert_eq!(store.load_newest(decode).unwrap().unwrap().0, "old");
        assert_eq!(std::fs::read(dir.join("ck.safetensors.corrupt.2")).unwrap(), b"torn again");
        assert_eq!(std::fs::read(dir.join("ck.safetensors.corrupt")).unwrap(), b"torn");
    }

    #[test]
    fn when_every_checkpoint_is_bad_the_error_names_each() {
        let dir = tmpdir("allbad");
        let store = CheckpointStore::new(&dir, "ck", 2);
        store.save(b"bad1").unwrap();
        store.save(b"bad2").unwrap();
        let err = store.load_newest(decode).unwrap_err().to_string();
        assert!(err.contains("ck.safetensors") && err.contains("ck.1.safetensors") && err.contains("checksum"), "{err}");
        assert_eq!(store.candidates().len(), 2, "with none usable, nothing is moved aside");
    }

    #[test]
    fn keep_one_holds_a_single_file() {
        let dir = tmpdir("one");
        let store = CheckpointStore::new(&dir, "ck", 1);
        store.save(b"ok:a").unwrap();
        store.save(b"ok:b").unwrap();
        assert_eq!(store.candidates(), vec![store.newest_path()]);
    }
}
