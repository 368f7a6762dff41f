//! The configuration's checks: [`ConfigError`] names the file, the field and the rule broken;
//! [`Check`] holds a file's rules, used by every stage's own config type beside its stage. A
//! leaf: it names no other module of the crate.

use std::fmt;
use std::path::{Path, PathBuf};

/// A configuration error: which file, which field, which rule.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file that holds the mistake.
    pub file: PathBuf,
    /// The field, as written in the file (`(file)`, `(syntax)` when none applies).
    pub field: String,
    /// The rule it breaks, in words.
    pub rule: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: field `{}`: {}",
            self.file.display(),
            self.field,
            self.rule
        )
    }
}

impl std::error::Error for ConfigError {}

/// Identifiers become file names (iceoryx2) and key-expression chunks (Zenoh).
pub fn validate_identifier_str(v: &str) -> Result<(), String> {
    if v.is_empty() || v.len() > 32 {
        return Err(format!("must be 1 to 32 characters, got {:?}", v));
    }
    if !v
        .chars()
        .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
    {
        return Err(format!(
            "may hold only ASCII letters, digits, '_' and '-', got {v:?}"
        ));
    }
    Ok(())
}

/// A file's rules, each error naming the file, the field and the rule (also used by the
/// controllers' own parameter sections, beside their laws).
pub struct Check<'a> {
    /// The file the rules are checked in (every error names it).
    pub file: &'a Path,
}

impl Check<'_> {
    /// The error for `field` breaking `rule`, naming this check's file.
    pub fn err(&self, field: &str, rule: &str) -> ConfigError {
        ConfigError {
            file: self.file.to_path_buf(),
            field: field.into(),
            rule: rule.into(),
        }
    }
    /// `v` is a finite number.
    pub fn finite(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() {
            Ok(())
        } else {
            Err(self.err(field, &format!("must be a finite number, got {v}")))
        }
    }
    /// `v` is finite and above zero.
    pub fn positive(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.err(field, &format!("must be positive, got {v}")))
        }
    }
    /// `v` is finite and zero or above.
    pub fn non_negative(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(self.err(field, &format!("must be zero or positive, got {v}")))
        }
    }
    /// Both of a pair are finite (the error names `field[i]`).
    pub fn finite_pair(&self, field: &str, v: [f64; 2]) -> Result<(), ConfigError> {
        self.finite(&format!("{field}[0]"), v[0])?;
        self.finite(&format!("{field}[1]"), v[1])
    }
    /// Both of a pair are finite and zero or above.
    pub fn non_negative_pair(&self, field: &str, v: [f64; 2]) -> Result<(), ConfigError> {
        self.non_negative(&format!("{field}[0]"), v[0])?;
        self.non_negative(&format!("{field}[1]"), v[1])
    }
    /// A `[min, max]` pair, finite, with min < max.
    pub fn ordered(&self, field: &str, v: [f64; 2]) -> Result<(), ConfigError> {
        self.finite_pair(field, v)?;
        if v[0] < v[1] {
            Ok(())
        } else {
            Err(self.err(
                field,
                &format!("must be [min, max] with min < max, got {v:?}"),
            ))
        }
    }
}
