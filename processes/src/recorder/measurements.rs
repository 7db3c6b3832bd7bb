//! The run's `measurements.csv`, written as the frames arrive rather than kept in memory: an hour
//! at 10 Hz is hundreds of megabytes of rows. Each frame's rows are one byte range of the file,
//! journaled with the frame after they were written, so a restarted recorder truncates whatever
//! follows its last journaled frame and carries on; a frame whose range a power cut lost is
//! dropped and replayed by fusion.

use anyhow::Context as _;
use std::fs::{File, OpenOptions};
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};
use terrain_record::rundir::MEASUREMENTS_HEADER;

/// Where one frame's rows are in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Rows {
    pub at: u64,
    pub len: u64,
}

impl Rows {
    pub fn end(&self) -> u64 {
        self.at + self.len
    }
}

pub struct MeasurementsFile {
    file: File,
    path: PathBuf,
    len: u64,
    sync: bool,
}

fn header() -> String {
    format!("{MEASUREMENTS_HEADER}\n")
}

impl MeasurementsFile {
    /// Bytes in the file now, or 0 if there is none (what a restore checks ranges against).
    pub fn existing_len(path: &Path) -> u64 {
        std::fs::metadata(path).map_or(0, |m| m.len())
    }

    /// Opens the file for appending after `valid_end` (the end of the last journaled frame's
    /// rows; 0 or the header's length when none), dropping anything after it; a new file
    /// starts with the header.
    pub fn open(path: &Path, valid_end: u64, sync: bool) -> anyhow::Result<Self> {
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .with_context(|| format!("open {}", path.display()))?;
        let head = header();
        let start = valid_end.max(head.len() as u64);
        let mut first = vec![0; head.len()];
        let has_header = file.read_exact(&mut first).is_ok() && first == head.as_bytes();
        let len = if has_header { start } else { 0 };
        file.set_len(len)
            .with_context(|| format!("truncate {}", path.display()))?;
        file.seek(SeekFrom::Start(len))?;
        let mut me = Self {
            file,
            path: path.to_path_buf(),
            len,
            sync,
        };
        if !has_header {
            me.append(&head)?;
        }
        Ok(me)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The header and the rows of `ranges`, in that order, as the file will hold them after
    /// [`Self::finish`]; the file itself is left as it is.
    pub fn rows_in_order(&mut self, ranges: &[Rows]) -> anyhow::Result<Vec<u8>> {
        self.file
            .flush()
            .with_context(|| format!("write {}", self.path.display()))?;
        let mut out = header().into_bytes();
        for r in ranges {
            let at = out.len();
            out.resize(at + r.len as usize, 0);
            self.file.seek(SeekFrom::Start(r.at))?;
            self.file
                .read_exact(&mut out[at..])
                .with_context(|| format!("read {} at byte {}", self.path.display(), r.at))?;
        }
        // Appends go on at the end.
        self.file.seek(SeekFrom::Start(self.len))?;
        Ok(out)
    }

    /// Appends one frame's rows; synced to disk when durable records are.
    pub fn append(&mut self, text: &str) -> anyhow::Result<Rows> {
        if let Err(e) = self.file.write_all(text.as_bytes()) {
            // A full disk can take half a row: cut it, so the file stays whole rows.
            let _ = self.file.set_len(self.len);
            let _ = self.file.seek(SeekFrom::Start(self.len));
            return Err(e).with_context(|| format!("append to {}", self.path.display()));
        }
        if self.sync {
            self.file
                .sync_data()
                .with_context(|| format!("sync {}", self.path.display()))?;
        }
        let rows = Rows {
            at: self.len,
            len: text.len() as u64,
        };
        self.len += rows.len;
        Ok(rows)
    }

    /// Puts the rows in frame order when they were not written in it (frames replayed after a
    /// restart arrive late): `ranges` in frame order. Copies range by range, so memory stays
    /// small whatever the file's size.
    pub fn finish(mut self, ranges: &[Rows]) -> anyhow::Result<()> {
        let head = header().len() as u64;
        let mut expected = head;
        let in_order = ranges.iter().all(|r| {
            let ok = r.at == expected;
            expected = r.end();
            ok
        }) && expected == self.len;
        self.file
            .flush()
            .with_context(|| format!("write {}", self.path.display()))?;
        if in_order {
            return Ok(());
        }
        let sorted = self.path.with_extension("csv.sorting");
        let mut out =
            File::create(&sorted).with_context(|| format!("create {}", sorted.display()))?;
        out.write_all(header().as_bytes())?;
        let mut buf = Vec::new();
        for r in ranges {
            buf.resize(r.len as usize, 0);
            self.file.seek(SeekFrom::Start(r.at))?;
            self.file
                .read_exact(&mut buf)
                .with_context(|| format!("read {} at byte {}", self.path.display(), r.at))?;
            out.write_all(&buf)
                .with_context(|| format!("write {}", sorted.display()))?;
        }
        out.sync_all().ok();
        std::fs::rename(&sorted, &self.path)
            .with_context(|| format!("rename {} to {}", sorted.display(), self.path.display()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tipp-rows-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn rows_out_of_order_are_put_in_frame_order_and_a_torn_tail_is_dropped() {
        let d = scratch("order");
        let path = d.join("measurements.csv");
        let mut f = MeasurementsFile::open(&path, 0, false).unwrap();
        let a = f.append("0,a\n").unwrap();
        let c = f.append("2,c\n").unwrap();
        // Written but never journaled: a crash came before the journal record.
        f.append("3,torn\n").unwrap();
        drop(f);
        let mut f = MeasurementsFile::open(&path, c.end(), false).unwrap();
        let b = f.append("1,b\n").unwrap();
        // Read in frame order without touching the file; appends still go to its end.
        let ordered = f.rows_in_order(&[a, b, c]).unwrap();
        assert_eq!(
            String::from_utf8(ordered).unwrap(),
            format!("{MEASUREMENTS_HEADER}\n0,a\n1,b\n2,c\n")
        );
        let d2 = f.append("4,d\n").unwrap();
        assert_eq!(d2.at, b.end());
        f.finish(&[a, b, c, d2]).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, format!("{MEASUREMENTS_HEADER}\n0,a\n1,b\n2,c\n4,d\n"));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_file_without_its_header_starts_again() {
        let d = scratch("header");
        let path = d.join("measurements.csv");
        std::fs::write(&path, "garbage").unwrap();
        let mut f = MeasurementsFile::open(&path, 7, false).unwrap();
        let r = f.append("0,a\n").unwrap();
        assert_eq!(r.at, header().len() as u64);
        f.finish(&[r]).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, format!("{MEASUREMENTS_HEADER}\n0,a\n"));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
