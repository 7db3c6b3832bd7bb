//! The config's one error type and the translation of TOML parse errors into it.

use std::fmt;

/// A configuration problem, always naming where it is and what value was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{origin}:{line}:{column}: {table}{key}{message}")]
    Parse {
        origin: String,
        line: usize,
        column: usize,
        /// `in [section] ` prefix when the error sits inside a table.
        table: String,
        /// ``key `section.key`: `` prefix when the error sits on a `key = value` line.
        key: String,
        message: String,
    },
    #[error("config key `{key}` = {value}: {reason}")]
    Invalid {
        key: String,
        value: String,
        reason: String,
    },
}

impl ConfigError {
    pub(crate) fn invalid(key: &str, value: impl fmt::Display, reason: impl Into<String>) -> Self {
        ConfigError::Invalid {
            key: key.to_string(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}

/// Turns a toml error into one line: file, line, column, the enclosing `[table]`, the message.
pub(crate) fn parse_error(e: &toml::de::Error, text: &str, origin: &str) -> ConfigError {
    let (line, column, table, key) = match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let line_start = before.rfind('\n').map_or(0, |i| i + 1);
            let column = before.len() - line_start + 1;
            // The enclosing table: the error's own line when it is a `[table]` header (a
            // missing key is reported there), else the nearest header above it.
            let line_text = text[line_start..].lines().next().unwrap_or("");
            let header = std::iter::once(line_text)
                .chain(before[..line_start].lines().rev())
                .map(str::trim)
                .find(|l| l.starts_with('['))
                .map(|l| l.split('#').next().unwrap_or(l).trim());
            let table = header.map(|h| format!("in {h} ")).unwrap_or_default();
            // The key of the `key = value` line the error points into, under its table; an
            // array of tables gets the index of its entry.
            let key = line_text
                .split_once('=')
                .map(|(k, _)| k.trim())
                .filter(|k| {
                    !k.is_empty()
                        && !k.starts_with('[')
                        && !k.starts_with('#')
                        && k.chars()
                            .all(|c| c.is_ascii_alphanumeric() || "_-.\"'".contains(c))
                })
                .map(|k| match header {
                    Some(h) if h.starts_with("[[") => {
                        let index = before[..line_start]
                            .lines()
                            .filter(|l| l.trim().split('#').next().unwrap_or("").trim() == h)
                            .count()
                            .saturating_sub(1);
                        let name = h.trim_matches(|c| c == '[' || c == ']').trim();
                        format!("key `{name}[{index}].{k}`: ")
                    }
                    Some(h) => {
                        let name = h.trim_matches(|c| c == '[' || c == ']').trim();
                        format!("key `{name}.{k}`: ")
                    }
                    None => format!("key `{k}`: "),
                })
                .unwrap_or_default();
            (line, column, table, key)
        }
        None => (0, 0, String::new(), String::new()),
    };
    ConfigError::Parse {
        origin: origin.to_string(),
        line,
        column,
        table,
        key,
        message: e.message().trim().replace('\n', " "),
    }
}
