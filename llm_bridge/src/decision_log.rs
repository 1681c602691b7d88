//! The decision log: one JSON object per line (scene, model, latency, tokens, answer,
//! verdict, reasoning) for offline evaluation. Bounded: when the next line would take the
//! file past `max_bytes`, it is renamed to `<path>.1` (replacing an older one) and a new
//! file is started, so the log never takes more than about twice `max_bytes` on disk.

use serde_json::Value;
use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

#[derive(Debug)]
pub struct DecisionLog {
    path: PathBuf,
    rotated: PathBuf,
    max_bytes: u64,
    file: File,
    size: u64,
}

impl DecisionLog {
    /// Opens (appends to) the log; `path` empty: no log.
    pub fn open(path: &str, max_bytes: u64) -> io::Result<Option<Self>> {
        if path.is_empty() {
            return Ok(None);
        }
        let path = PathBuf::from(path);
        if let Some(dir) = path.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir)?;
        }
        let file = open_append(&path)?;
        let size = file.metadata()?.len();
        let mut rotated = path.clone().into_os_string();
        rotated.push(".1");
        Ok(Some(Self {
            path,
            rotated: PathBuf::from(rotated),
            max_bytes,
            file,
            size,
        }))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record as a line, rotating first if it would not fit.
    pub fn write(&mut self, record: &Value) -> io::Result<()> {
        let mut line = record.to_string();
        line.push('\n');
        let len = line.len() as u64;
        if self.size > 0 && self.size + len > self.max_bytes {
            self.file.flush()?;
            std::fs::rename(&self.path, &self.rotated)?;
            self.file = open_append(&self.path)?;
            self.size = 0;
        }
        self.file.write_all(line.as_bytes())?;
        self.size += len;
        Ok(())
    }
}

fn open_append(p: &Path) -> io::Result<File> {
    OpenOptions::new().create(true).append(true).open(p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn lines_are_json_and_the_log_rotates_within_its_bound() {
        let dir = std::env::temp_dir().join(format!("corra-dlog-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("sub/decisions.jsonl");
        let max = 4096;
        let mut log = DecisionLog::open(path.to_str().unwrap(), max)
            .unwrap()
            .unwrap();
        for i in 0..200 {
            log.write(&json!({"i": i, "pad": "x".repeat(50)})).unwrap();
            let size = std::fs::metadata(&path).unwrap().len();
            assert!(size <= max, "log grew to {size} > {max}");
        }
        let rotated = dir.join("sub/decisions.jsonl.1");
        let old = std::fs::read_to_string(&rotated).unwrap();
        let new = std::fs::read_to_string(&path).unwrap();
        let last: Vec<i64> = new
            .lines()
            .map(|l| {
                serde_json::from_str::<Value>(l).unwrap()["i"]
                    .as_i64()
                    .unwrap()
            })
            .collect();
        assert_eq!(*last.last().unwrap(), 199);
        let first_new = last[0];
        let old_last = old
            .lines()
            .last()
            .map(|l| {
                serde_json::from_str::<Value>(l).unwrap()["i"]
                    .as_i64()
                    .unwrap()
            })
            .unwrap();
        assert_eq!(old_last + 1, first_new, "no line lost at rotation");
        // Reopening appends.
        drop(log);
        let mut log = DecisionLog::open(path.to_str().unwrap(), max)
            .unwrap()
            .unwrap();
        log.write(&json!({"i": 200})).unwrap();
        assert!(
            std::fs::read_to_string(&path)
                .unwrap()
                .contains("{\"i\":200}")
        );
        assert!(DecisionLog::open("", max).unwrap().is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
