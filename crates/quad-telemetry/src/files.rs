//! Where a log's files go, and how long they stay: a log never overwrites an
//! existing file (the crash a log is meant to explain must survive the
//! restart that follows it). A file named explicitly is created at exactly
//! that path, and refused if something is there; a recording directory gets
//! names that carry the start time and the boot, and a retention cap (total
//! size, file count) that deletes the oldest recordings, never the open one.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// How many and how much a recording directory keeps.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Retention {
    /// Total bytes of the directory's recordings, at most (the open file counts).
    pub max_bytes: Option<u64>,
    /// Recordings kept, at most (the open file counts).
    pub max_files: Option<usize>,
}

/// Where the writer puts its files.
#[derive(Debug, Clone, PartialEq)]
pub enum LogTarget {
    /// Exactly this path; a rotation's next files are `STEM.1.EXT`, `STEM.2.EXT`, … beside it.
    File(PathBuf),
    /// `quad-<UTC start>-<boot>-<n>.mcap` files in this directory, under a retention cap.
    Directory { dir: PathBuf, keep: Retention },
}

/// The prefix and extension of a recording directory's files (what retention may delete).
const PREFIX: &str = "quad-";
const EXT: &str = ".mcap";

impl LogTarget {
    /// The path of the `n`-th file (0: the first) opened at `now`.
    pub fn path(&self, n: usize, now: SystemTime) -> PathBuf {
        match self {
            LogTarget::File(base) if n == 0 => base.clone(),
            LogTarget::File(base) => {
                let stem = base.file_stem().map_or("log".into(), |s| s.to_string_lossy().to_string());
                let ext = base.extension().map_or("mcap".into(), |s| s.to_string_lossy().to_string());
                base.with_file_name(format!("{stem}.{n}.{ext}"))
            }
            LogTarget::Directory { dir, .. } => dir.join(format!("{PREFIX}{}-{}-{n:03}{EXT}", utc_stamp(now), boot_id())),
        }
    }

    /// Deletes the directory's oldest recordings until the cap holds, never
    /// `open`; returns what was deleted. A file target keeps everything.
    pub fn apply_retention(&self, open: &Path) -> std::io::Result<Vec<PathBuf>> {
        let LogTarget::Directory { dir, keep } = self else { return Ok(Vec::new()) };
        let mut files: Vec<(SystemTime, PathBuf, u64)> = Vec::new();
        for e in std::fs::read_dir(dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().to_string();
            let md = e.metadata()?;
            if md.is_file() && name.starts_with(PREFIX) && name.ends_with(EXT) {
                files.push((md.modified().unwrap_or(UNIX_EPOCH), e.path(), md.len()));
            }
        }
        // oldest first: by modification time, then by name (its start time and sequence)
        files.sort();
        let mut total: u64 = files.iter().map(|f| f.2).sum();
        let mut count = files.len();
        let mut deleted = Vec::new();
        for (_, path, len) in files {
            let over = keep.max_bytes.is_some_and(|b| total > b) || keep.max_files.is_some_and(|n| count > n);
            if !over {
                break;
            }
            if path == open {
                continue;
            }
            std::fs::remove_file(&path)?;
            total -= len;
            count -= 1;
            deleted.push(path);
        }
        Ok(deleted)
    }
}

/// `YYYYMMDDTHHMMSSZ`, UTC (civil date from days since the epoch, Howard Hinnant's algorithm).
pub fn utc_stamp(t: SystemTime) -> String {
    let s = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rem) = ((s / 86_400) as i64, s % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!("{year:04}{month:02}{day:02}T{:02}{:02}{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

/// The first 8 hex digits of this boot's id (the kernel's), or `noboot`: two
/// boots' recordings never share a name, even with a clock that went back
/// (a Raspberry Pi has no real-time clock).
pub fn boot_id() -> String {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .ok()
        .map(|s| s.chars().filter(char::is_ascii_hexdigit).take(8).collect::<String>())
        .filter(|s| s.len() == 8)
        .unwrap_or_else(|| "noboot".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn utc_stamps_match_known_dates() {
        assert_eq!(utc_stamp(UNIX_EPOCH), "19700101T000000Z");
        // 2000-02-29 12:34:56 (a leap day), 2026-12-24 01:02:03
        assert_eq!(utc_stamp(UNIX_EPOCH + Duration::from_secs(951_827_696)), "20000229T123456Z");
        assert_eq!(utc_stamp(UNIX_EPOCH + Duration::from_secs(1_798_074_123)), "20261224T010203Z");
    }

    #[test]
    fn rotation_names_and_retention_keep_the_newest_and_the_open_file() {
        let f = LogTarget::File(PathBuf::from("/x/run.mcap"));
        assert_eq!(f.path(0, UNIX_EPOCH), PathBuf::from("/x/run.mcap"));
        assert_eq!(f.path(2, UNIX_EPOCH), PathBuf::from("/x/run.2.mcap"));
        let dir = std::env::temp_dir().join(format!("quad-retention-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let t = LogTarget::Directory { dir: dir.clone(), keep: Retention { max_bytes: Some(2500), max_files: Some(3) } };
        let name = t.path(7, UNIX_EPOCH + Duration::from_secs(1_798_074_123));
        let n = name.file_name().unwrap().to_string_lossy().to_string();
        assert!(n.starts_with("quad-20261224T010203Z-") && n.ends_with("-007.mcap"), "{n}");
        let mut paths = Vec::new();
        for k in 0..5 {
            let p = dir.join(format!("quad-2026122{k}T000000Z-abcdef01-000.mcap"));
            std::fs::write(&p, vec![0u8; 1000]).unwrap();
            let when = UNIX_EPOCH + Duration::from_secs(1_000_000 + k);
            std::fs::File::options().write(true).open(&p).unwrap().set_modified(when).unwrap();
            paths.push(p);
        }
        // not a recording: never touched
        std::fs::write(dir.join("notes.txt"), "keep").unwrap();
        // the oldest is the open one (a clock that went back): kept, the next oldest go
        let deleted = t.apply_retention(&paths[0]).unwrap();
        assert_eq!(deleted, vec![paths[1].clone(), paths[2].clone(), paths[3].clone()]);
        assert!(paths[0].exists() && paths[4].exists() && dir.join("notes.txt").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
