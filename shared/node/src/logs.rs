//! Timestamped log files. The terminal keeps its short lines; a file gets every line with the
//! wall-clock time (RFC 3339, UTC) in front. A command's own log goes through [`FileSink`],
//! which a file is attached to once the command knows where its run goes; the launcher copies
//! each pipeline process's stderr line by line into a file of its own ([`tee_lines`]), so a
//! replacement process in any language is logged without knowing about it.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::time::{FormatTime, SystemTime};

/// The file of this process's own log, once attached.
static SINK: OnceLock<Mutex<Option<(PathBuf, File)>>> = OnceLock::new();

fn sink() -> &'static Mutex<Option<(PathBuf, File)>> {
    SINK.get_or_init(|| Mutex::new(None))
}

/// Now as RFC 3339 in UTC with microseconds, e.g. `2026-12-18T16:30:00.123456Z`.
pub fn timestamp() -> String {
    let mut s = String::new();
    let _ = SystemTime.format_time(&mut Writer::new(&mut s));
    s
}

/// Opens `path` for appending, making its folder.
pub fn open_append(path: &Path) -> std::io::Result<File> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
}

/// From now on this process's log lines are appended to `path` too.
pub fn attach(path: &Path) -> std::io::Result<()> {
    let file = open_append(path)?;
    *sink().lock().unwrap_or_else(|e| e.into_inner()) = Some((path.to_path_buf(), file));
    Ok(())
}

/// Stops writing to the attached file and returns its path.
pub fn detach() -> Option<PathBuf> {
    sink()
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .take()
        .map(|(p, _)| p)
}

/// The `tracing` writer of the attached file: lines are dropped while none is attached.
#[derive(Debug, Clone, Copy, Default)]
pub struct FileSink;

impl Write for FileSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if let Some((_, f)) = sink().lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            // A log line that cannot be written must not stop the process.
            let _ = f.write_all(buf);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> MakeWriter<'a> for FileSink {
    type Writer = FileSink;

    fn make_writer(&'a self) -> Self::Writer {
        FileSink
    }
}

/// Copies `from` line by line to this process's stderr, and with a timestamp in front to
/// `file` (if any), until it ends; `on_line` sees each line. Write errors are ignored: logging
/// never stops a mission.
pub fn tee_lines(from: impl Read, mut file: Option<File>, mut on_line: impl FnMut(&[u8])) {
    let mut reader = BufReader::new(from);
    let mut line = Vec::new();
    loop {
        line.clear();
        match reader.read_until(b'\n', &mut line) {
            Ok(0) | Err(_) => break,
            Ok(_) => {
                let _ = std::io::stderr().write_all(&line);
                on_line(&line);
                let Some(file) = file.as_mut() else { continue };
                if !line.ends_with(b"\n") {
                    line.push(b'\n');
                }
                let mut stamped = timestamp().into_bytes();
                stamped.push(b' ');
                stamped.extend_from_slice(&line);
                let _ = file.write_all(&stamped);
            }
        }
    }
}

/// Moves every file of `from` into `to` (made if needed), then removes `from`.
pub fn move_folder(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        let target = to.join(e.file_name());
        if std::fs::rename(e.path(), &target).is_err() {
            // Another file system: copy instead.
            std::fs::copy(e.path(), &target)?;
        }
    }
    std::fs::remove_dir_all(from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_are_rfc3339_utc() {
        let t = timestamp();
        assert_eq!(t.len(), "2026-12-18T16:30:00.123456Z".len(), "{t}");
        assert!(t.ends_with('Z') && t.as_bytes()[10] == b'T', "{t}");
    }

    #[test]
    fn teed_lines_are_stamped_in_the_file() {
        let dir = std::env::temp_dir().join(format!("terrain-logs-{}", std::process::id()));
        let path = dir.join("p.log");
        let _ = std::fs::remove_dir_all(&dir);
        tee_lines(&b"one\ntwo"[..], Some(open_append(&path).unwrap()), |_| {});
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 2);
        assert!(
            lines[0].ends_with("Z one") && lines[1].ends_with("Z two"),
            "{text}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
