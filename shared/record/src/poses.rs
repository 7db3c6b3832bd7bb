//! The poses CSV of `terrain-ipp survey`: a user's own flight plan. Every error names the file
//! and the line.

use std::path::Path;
use terrain_sim::io::IoError;

fn format_err(path: &Path, reason: impl Into<String>) -> IoError {
    IoError::Format {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// One capture of a user's flight plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Line of the file it came from (1-based), for error messages.
    pub line: usize,
    /// Capture time; None when the file has no `t_s` column.
    pub t_s: Option<f64>,
    pub x_m: f64,
    pub y_m: f64,
    pub altitude_m: f64,
}

/// Reads a poses CSV: a header naming the columns `x`, `y`, `altitude` (any order) and optionally
/// `t_s`, then one capture per line. Blank lines and lines starting with `#` are skipped.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>, IoError> {
    let text = std::fs::read_to_string(path).map_err(|e| crate::formats::io_err(path, e))?;
    parse_poses(&text, path)
}

pub fn parse_poses(text: &str, path: &Path) -> Result<Vec<Pose>, IoError> {
    // Spreadsheets save CSV with a byte-order mark; it is not part of the first column's name.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((header_index, header)) = lines.next() else {
        return Err(format_err(
            path,
            "empty file: expected a header `x,y,altitude`",
        ));
    };
    let header_line = header_index + 1;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| names.iter().position(|n| *n == name);
    for (i, n) in names.iter().enumerate() {
        if !["x", "y", "altitude", "t_s"].contains(n) {
            return Err(format_err(
                path,
                format!(
                    "line {header_line}: unknown column `{n}` (expected x, y, altitude and optionally t_s)"
                ),
            ));
        }
        if names[..i].contains(n) {
            return Err(format_err(
                path,
                format!("line {header_line}: column `{n}` appears twice in header `{header}`"),
            ));
        }
    }
    let col = |name: &str| {
        find(name).ok_or_else(|| {
            format_err(
                path,
                format!("line {header_line}: missing column `{name}` in header `{header}`"),
            )
        })
    };
    let (ix, iy, ia) = (col("x")?, col("y")?, col("altitude")?);
    let it = find("t_s");
    let mut poses = Vec::new();
    for (lineno, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(format_err(
                path,
                format!(
                    "line {}: expected {} fields, found {}",
                    lineno + 1,
                    names.len(),
                    fields.len()
                ),
            ));
        }
        let num = |i: usize| -> Result<f64, IoError> {
            let s = fields[i];
            let v: f64 = s.parse().map_err(|_| {
                format_err(
                    path,
                    format!(
                        "line {}: column `{}` = `{s}` is not a number",
                        lineno + 1,
                        names[i]
                    ),
                )
            })?;
            if !v.is_finite() {
                return Err(format_err(
                    path,
                    format!(
                        "line {}: column `{}` = {v} is not finite",
                        lineno + 1,
                        names[i]
                    ),
                ));
            }
            Ok(v)
        };
        let pose = Pose {
            line: lineno + 1,
            t_s: it.map(num).transpose()?,
            x_m: num(ix)?,
            y_m: num(iy)?,
            altitude_m: num(ia)?,
        };
        if let (Some(t), Some(prev)) = (pose.t_s, poses.last().and_then(|p: &Pose| p.t_s))
            && t < prev
        {
            return Err(format_err(
                path,
                format!(
                    "line {}: t_s = {t} goes back in time (previous {prev})",
                    lineno + 1
                ),
            ));
        }
        poses.push(pose);
    }
    if poses.is_empty() {
        return Err(format_err(path, "no poses after the header"));
    }
    Ok(poses)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_parse_and_errors_name_the_line() {
        let p = Path::new("p.csv");
        let ok = parse_poses("x,y,altitude\n1,2,3\n\n# c\n4,5,6\n", p).unwrap();
        assert_eq!(ok.len(), 2);
        assert_eq!(ok[1].altitude_m, 6.0);
        let e = parse_poses("x,altitude\n1,2\n", p).unwrap_err().to_string();
        assert!(e.contains("missing column `y`"), "{e}");
        let e = parse_poses("x,y,altitude\n1,NaN,3\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("`y` = NaN"), "{e}");
        let e = parse_poses("x,y,altitude\n1,2\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2: expected 3 fields"), "{e}");
        let e = parse_poses("x,y,z\n", p).unwrap_err().to_string();
        assert!(e.contains("unknown column `z`"), "{e}");
        let t = parse_poses("t_s,x,y,altitude\n0,1,2,3\n5,1,2,3\n", p).unwrap();
        assert_eq!(t[1].t_s, Some(5.0));
        let e = parse_poses("t_s,x,y,altitude\n5,1,2,3\n1,1,2,3\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("back in time"), "{e}");
    }
}
