//! The gateway's settings file (`--config FILE`): the same keys as the command-line flags.
//!
//! Owns the file's shape and its validation. Unknown keys are refused (a misspelt
//! `key_hex` must not silently leave a gateway unauthenticated-looking); every error names
//! the key. Flags given on the command line win over the file.
//!
//! ```toml
//! server = "belfry.example.net:7700"
//! gateway_id = "G1"
//! key_hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"
//! max_delay_ms = 10          # optional: batching delay
//! buffer_mb = 32             # optional: resend buffer bound
//! status_listen = "127.0.0.1:7710"   # optional: GET /status
//! status_interval_s = 10     # optional: period of the status log line (0: off)
//!
//! [serial]                   # for `belfry-gateway serial`
//! port = "/dev/serial/by-id/usb-Belfry_Beacon-if00"
//! baud = 115200
//!
//! [udp]                      # for `belfry-gateway udp`
//! listen = "0.0.0.0:7800"
//! allow_from = ["10.0.0.21", "10.0.0.22"]   # optional: only these senders
//!
//! [spool]                    # optional: the on-disk spool of `serial` and `udp`
//! path = "/var/lib/belfry-gateway/spool-G1"  # default: see docs/gateway.md
//! max_mib = 1024             # bound; when full the oldest frames go first
//! commit_ms = 10             # group-commit interval
//! enabled = true             # false: memory only (a crash loses what is buffered)
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// The settings file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayFile {
    /// The server's UDP ingest, `HOST:PORT`.
    pub server: Option<String>,
    /// This gateway's id.
    pub gateway_id: Option<String>,
    /// The gateway's HMAC key, hex.
    pub key_hex: Option<String>,
    /// Batching delay, milliseconds.
    pub max_delay_ms: Option<f64>,
    /// Resend buffer bound, MiB.
    pub buffer_mb: Option<f64>,
    /// Address of the status endpoint.
    pub status_listen: Option<String>,
    /// Period of the status log line, seconds (0: off).
    pub status_interval_s: Option<f64>,
    /// The serial source.
    pub serial: Option<SerialFile>,
    /// The UDP source.
    pub udp: Option<UdpFile>,
    /// The on-disk spool.
    pub spool: Option<SpoolFile>,
}

/// `[serial]`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SerialFile {
    /// Device path.
    pub port: Option<PathBuf>,
    /// Baud rate.
    pub baud: Option<u32>,
}

/// `[udp]`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UdpFile {
    /// Listen address.
    pub listen: Option<String>,
    /// Sender addresses allowed (none: any).
    pub allow_from: Option<Vec<std::net::IpAddr>>,
}

/// `[spool]`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpoolFile {
    /// The spool's directory.
    pub path: Option<PathBuf>,
    /// Bound of the spool, MiB.
    pub max_mib: Option<f64>,
    /// Group-commit interval, milliseconds.
    pub commit_ms: Option<f64>,
    /// `false`: no spool.
    pub enabled: Option<bool>,
}

/// Why a settings file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML of this shape; the message names the key.
    #[error("invalid gateway settings {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong (from the TOML parser: line, column, key).
        message: String,
    },
}

impl GatewayFile {
    /// Parses settings text.
    ///
    /// # Errors
    /// Invalid TOML, an unknown key, a value of the wrong type.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    /// Reads a settings file.
    ///
    /// # Errors
    /// [`ConfigError`].
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text).map_err(|message| ConfigError::Parse {
            path: path.to_path_buf(),
            message,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_example_parses() {
        let doc = include_str!("config.rs");
        let example: String = doc
            .lines()
            .skip_while(|l| !l.starts_with("//! ```toml"))
            .skip(1)
            .take_while(|l| !l.starts_with("//! ```"))
            .map(|l| format!("{}\n", l.trim_start_matches("//!").trim_start()))
            .collect();
        let f = GatewayFile::from_toml(&example).unwrap();
        assert_eq!(f.gateway_id.as_deref(), Some("G1"));
        assert_eq!(f.serial.unwrap().baud, Some(115_200));
        assert_eq!(f.udp.unwrap().listen.as_deref(), Some("0.0.0.0:7800"));
        let spool = f.spool.unwrap();
        assert_eq!(
            (spool.max_mib, spool.commit_ms, spool.enabled),
            (Some(1024.0), Some(10.0), Some(true))
        );
    }

    #[test]
    fn unknown_and_mistyped_keys_are_named() {
        let e = GatewayFile::from_toml("key_hexx = \"00\"").unwrap_err();
        assert!(e.contains("key_hexx"), "{e}");
        let e = GatewayFile::from_toml("[serial]\nbaud = \"fast\"").unwrap_err();
        assert!(e.contains("baud"), "{e}");
    }
}
