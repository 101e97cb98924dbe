//! The facility file: its types, defaults and validation.
//!
//! The keys are a contract (`design.md`); this module owns their meaning and their defaults,
//! and validates a parsed file as a whole before anything uses it, with errors that name the
//! key (`anchors[2].position`, `tracking.dims`). Parsing takes text, never a path: reading the
//! file is the binaries' business. Unknown keys are rejected so a typo (`proces_noise`) is an
//! error rather than a silently ignored setting.
//!
//! An `[[anchors]]` entry is `belfry_proto::api::Anchor`, the same type the anchors API
//! serves; what its keys mean for tracking (the default range variance and range error, the
//! scale correction) is here, as methods of [`TrackingConfig`].

use std::collections::HashSet;

use belfry_proto::GatewayId;
use belfry_proto::api::Anchor;
use belfry_proto::api::Ranging;
use belfry_proto::api::Zone;
use serde::{Deserialize, Serialize};

mod mqtt;
mod obstacles;
mod tracking;
mod webhooks;

pub use mqtt::{BrokerAddr, MqttConfig};
pub use obstacles::{MAX_OBSTACLES, Obstacle, validate_obstacles};
use tracking::validate_tracking;
pub use tracking::{
    BodyShadowingConfig, EtoaWindow, ExcessConfig, GateConfig, Init, Model, NlosConfig, NlosMethod,
    OdometryConfig, ProfileConfig, TrackingConfig,
};
pub use webhooks::{
    MAX_WEBHOOK_BACKOFF_S, MAX_WEBHOOK_FILTER_IDS, MAX_WEBHOOK_TIMEOUT_S, WebhookConfig,
    validate_webhooks,
};

/// Whether CSS scale correction applies to anchors of this technology by default (CSS
/// ranges carry a common scale error that the correction estimates; the others do not).
#[must_use]
pub fn scale_corrected_by_default(r: Ranging) -> bool {
    matches!(r, Ranging::Css)
}

/// `[server]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// HTTP listen address.
    pub http_listen: String,
    /// UDP ingest listen address.
    pub udp_listen: String,
    /// Browser origins (`scheme://host[:port]`) allowed to open the WebSocket stream besides
    /// the server's own; `"*"` allows any. Requests without an `Origin` (non-browser
    /// clients) are not affected.
    pub allowed_origins: Vec<String>,
    /// WebSocket stream connections at once, over all clients.
    pub max_ws_connections: usize,
    /// HTTP connections open at once (streams included); keep it below the process's file
    /// limit (`ulimit -n`), so that the server always has descriptors for its own files.
    pub max_http_connections: usize,
    /// HTTP connections open at once from one client address (an IPv6 client by its /64):
    /// one host cannot take every slot. Behind a reverse proxy every connection comes from
    /// the proxy: raise it to `max_http_connections` there.
    pub max_http_connections_per_client: usize,
    /// Seconds without an authentic datagram after which a gateway that was sending is
    /// reported down (a `gateway_down` event; `gateway_up` when it sends again).
    pub gateway_down_after_s: f64,
    /// Seconds during which tags were estimated within `anchor_reach_m` of an anchor but
    /// none ranged to it, after which it is reported down (`anchor_down`; `anchor_up` at its
    /// next range).
    pub anchor_down_after_s: f64,
    /// How near a tag must be estimated (3-D distance, metres) for an anchor to be expected
    /// to range to it.
    pub anchor_reach_m: f64,
    /// Seconds a client has to send a request's headers once it started (slowloris).
    pub header_read_timeout_s: f64,
    /// WebSocket stream connections at once per token (with `[auth]`; an open API has only
    /// the global cap).
    pub max_ws_connections_per_token: usize,
    /// PEM certificate chain for HTTPS (with `tls_key`); relative to the facility file.
    pub tls_cert: Option<String>,
    /// PEM private key of `tls_cert` (PKCS#8, PKCS#1 or SEC1).
    pub tls_key: Option<String>,
    /// Seconds a read (`GET`) has to be answered (the response's head; a streamed body, an
    /// export or the WebSocket after its upgrade are not cut): then 503 with a JSON error.
    /// Changes are bounded by the store's busy timeout instead.
    pub request_timeout_s: f64,
    /// Seconds between the server's pings on a WebSocket stream.
    pub ws_ping_interval_s: f64,
    /// Seconds a WebSocket client may stay silent (no pong, no message) before the server
    /// closes its stream (1011): a peer that vanished without closing.
    pub ws_pong_timeout_s: f64,
    /// Seconds one write to a WebSocket client may take before the server gives the client
    /// up: a client that stopped reading (its TCP window full) holds no task for ever.
    pub ws_write_timeout_s: f64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            http_listen: "127.0.0.1:8080".into(),
            udp_listen: "127.0.0.1:7700".into(),
            allowed_origins: Vec::new(),
            max_ws_connections: 1_000,
            max_ws_connections_per_token: 100,
            max_http_connections: 1_000,
            max_http_connections_per_client: 100,
            gateway_down_after_s: 30.0,
            anchor_down_after_s: 60.0,
            anchor_reach_m: 10.0,
            header_read_timeout_s: 10.0,
            tls_cert: None,
            tls_key: None,
            request_timeout_s: 30.0,
            ws_ping_interval_s: 15.0,
            ws_pong_timeout_s: 60.0,
            ws_write_timeout_s: 30.0,
        }
    }
}

/// `[storage]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StorageConfig {
    /// SQLite file, created and migrated at start-up.
    pub path: String,
    /// Also store raw frames, for re-processing.
    pub store_frames: bool,
    /// Delete positions and frames older than this many days (none: keep forever).
    pub retention_days: Option<f64>,
    /// Directory of the frame journal (every acknowledged datagram until a checkpoint covers
    /// it); default: the database path with `.journal` appended.
    pub journal_path: Option<String>,
    /// Seconds between checkpoints of tracker state (what a restart continues from and how
    /// much journal it re-processes).
    pub checkpoint_interval_s: f64,
}

impl Default for StorageConfig {
    fn default() -> Self {
        Self {
            path: "belfry.db".into(),
            store_frames: false,
            retention_days: None,
            journal_path: None,
            checkpoint_interval_s: 10.0,
        }
    }
}

impl StorageConfig {
    /// The frame journal's directory.
    #[must_use]
    pub fn journal_dir(&self) -> std::path::PathBuf {
        self.journal_path
            .as_ref()
            .map_or_else(|| format!("{}.journal", self.path).into(), Into::into)
    }
}

/// `[floorplan]`: the image the dashboard draws under the map. Core only holds and checks the
/// keys; the server reads the file (and an image uploaded through its API wins over it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FloorplanConfig {
    /// PNG, JPEG or SVG file; a relative path is relative to the facility file's directory.
    pub image: String,
    /// The rectangle of the facility frame the image covers, `[xmin, ymin, xmax, ymax]`,
    /// metres: the image's left edge is at `xmin`, its bottom edge at `ymin`.
    pub bounds_m: [f64; 4],
}

/// Checks a floor plan's bounds: finite, `xmin < xmax`, `ymin < ymax`.
///
/// # Errors
/// [`ConfigError::Invalid`] naming `key`.
pub fn validate_floorplan_bounds(key: &str, b: [f64; 4]) -> Result<(), ConfigError> {
    if b.iter().any(|v| !v.is_finite()) {
        return Err(invalid(
            key,
            "must be 4 finite numbers [xmin, ymin, xmax, ymax]",
        ));
    }
    if b[0] >= b[2] || b[1] >= b[3] {
        return Err(invalid(
            key,
            format!("must have xmin < xmax and ymin < ymax, is {b:?}"),
        ));
    }
    Ok(())
}

/// `[[gateways]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayConfig {
    /// Gateway id, as datagrams name it.
    pub id: GatewayId,
    /// HMAC-SHA256 key, hex.
    pub key_hex: String,
}

/// `[auth]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuthConfig {
    /// Bearer tokens allowed to read.
    pub read_tokens: Vec<String>,
    /// Bearer tokens allowed to read and change.
    pub admin_tokens: Vec<String>,
}

/// `[facility]`: what names this facility to the outside.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FacilityMeta {
    /// The site's name in MQTT topics (`belfry/{site}/...`): 1-64 characters of
    /// `[A-Za-z0-9_-]`, since it is one topic level (no `/`, `+`, `#`, no spaces).
    pub site: String,
}

impl Default for FacilityMeta {
    fn default() -> Self {
        Self {
            site: "default".into(),
        }
    }
}

/// Checks a site name: 1-64 characters of `[A-Za-z0-9_-]`.
///
/// # Errors
/// [`ConfigError::Invalid`] naming `facility.site`.
pub fn validate_site(site: &str) -> Result<(), ConfigError> {
    if site.is_empty() || site.len() > 64 {
        return Err(invalid(
            "facility.site",
            format!("must be 1-64 characters, is {}", site.chars().count()),
        ));
    }
    if let Some(c) = site
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-')))
    {
        return Err(invalid(
            "facility.site",
            format!("contains {c:?}; allowed are A-Z a-z 0-9 _ - (it is an MQTT topic level)"),
        ));
    }
    Ok(())
}

/// The whole facility file.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Facility {
    /// The facility's name to the outside (`[facility] site`).
    #[serde(default)]
    pub facility: FacilityMeta,
    /// The anchors.
    #[serde(default)]
    pub anchors: Vec<Anchor>,
    /// Tracking settings.
    #[serde(default)]
    pub tracking: TrackingConfig,
    /// Listen addresses.
    #[serde(default)]
    pub server: ServerConfig,
    /// Storage.
    #[serde(default)]
    pub storage: StorageConfig,
    /// Gateways and their keys.
    #[serde(default)]
    pub gateways: Vec<GatewayConfig>,
    /// API tokens; absent: the API is open.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auth: Option<AuthConfig>,
    /// A simulated facility's tags and noise (scenario files), unparsed: the simulator owns
    /// its meaning and its validation (`sim::Scenario` parses it from the same text). Kept
    /// here so that a scenario file is a valid facility file; ignored by the tracker.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulation: Option<toml::Table>,
    /// The dashboard's floor plan image; ignored by the tracker.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floorplan: Option<FloorplanConfig>,
    /// Publishing to an MQTT broker; absent: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mqtt: Option<MqttConfig>,
    /// The zones (`[[zones]]`) the zone engine (`crate::zones`) tells enters and exits of.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub zones: Vec<Zone>,
    /// HTTP receivers of the events (`[[webhooks]]`), fed from the stored events.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub webhooks: Vec<WebhookConfig>,
    /// What blocks the line of sight (`[[obstacles]]`: racks, walls), for the tracker's
    /// obstacle map.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles: Vec<Obstacle>,
}

/// What is wrong with a facility file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The text is not valid TOML of the expected shape.
    #[error("{0}")]
    Parse(String),
    /// A key has an invalid value.
    #[error("`{key}`: {reason}")]
    Invalid {
        /// The key, e.g. `anchors[2].position`.
        key: String,
        /// Why it is refused.
        reason: String,
    },
}

fn invalid(key: impl Into<String>, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.into(),
        reason: reason.into(),
    }
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be a positive number, is {v}")))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be zero or positive, is {v}")))
    }
}

impl Facility {
    /// Parses and validates a facility file. A `[simulation]` table is kept unparsed and
    /// unchecked; `sim::Scenario::from_toml` parses and validates a scenario file.
    ///
    /// # Errors
    /// [`ConfigError::Parse`] with TOML's location for syntax and type errors,
    /// [`ConfigError::Invalid`] naming the key for values that fail validation.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let f: Facility = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        f.validate()?;
        Ok(f)
    }

    /// Checks every value; called by [`Facility::from_toml`], and by whoever builds a
    /// `Facility` in code or changes one (the anchors API).
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        validate_site(&self.facility.site)?;
        validate_zones(&self.zones)?;
        validate_obstacles(&self.obstacles)?;
        let mut ids = HashSet::new();
        for (i, a) in self.anchors.iter().enumerate() {
            validate_anchor(a, &format!("anchors[{i}]"))?;
            if !ids.insert(a.id.as_str()) {
                return Err(invalid(
                    format!("anchors[{i}].id"),
                    format!("duplicate anchor id {:?}", a.id.as_str()),
                ));
            }
        }
        validate_tracking(&self.tracking, "tracking")?;
        let mut names = HashSet::new();
        for (i, p) in self.tracking.profiles.iter().enumerate() {
            let key = format!("tracking.profiles[{i}]");
            if p.name.is_empty() {
                return Err(invalid(format!("{key}.name"), "must not be empty"));
            }
            if !names.insert(p.name.as_str()) {
                return Err(invalid(format!("{key}.name"), "duplicate profile name"));
            }
            if p.tags.is_empty() && p.kinds.is_empty() {
                return Err(invalid(
                    key,
                    "needs `match` (tag id patterns) or `kinds` to say which tags it applies to",
                ));
            }
            for (j, pattern) in p.tags.iter().enumerate() {
                glob::Pattern::new(pattern)
                    .map_err(|e| invalid(format!("{key}.match[{j}]"), e.to_string()))?;
            }
            validate_tracking(&self.tracking.profile(i)?, &key)?;
        }
        for (i, o) in self.server.allowed_origins.iter().enumerate() {
            let ok = o == "*"
                || ((o.starts_with("http://") || o.starts_with("https://"))
                    && !o.ends_with('/')
                    && o.split_once("://")
                        .is_some_and(|(_, rest)| !rest.is_empty() && !rest.contains('/')));
            if !ok {
                return Err(invalid(
                    format!("server.allowed_origins[{i}]"),
                    "must be \"*\" or scheme://host[:port] (http or https, no path)",
                ));
            }
        }
        match (&self.server.tls_cert, &self.server.tls_key) {
            (Some(_), None) => {
                return Err(invalid("server.tls_key", "tls_cert needs tls_key too"));
            }
            (None, Some(_)) => {
                return Err(invalid("server.tls_cert", "tls_key needs tls_cert too"));
            }
            (Some(c), Some(k)) if c.is_empty() || k.is_empty() => {
                return Err(invalid("server.tls_cert", "paths must not be empty"));
            }
            _ => {}
        }
        if self.server.max_http_connections == 0 {
            return Err(invalid("server.max_http_connections", "must be at least 1"));
        }
        if self.server.max_http_connections_per_client == 0 {
            return Err(invalid(
                "server.max_http_connections_per_client",
                "must be at least 1",
            ));
        }
        positive(
            "server.gateway_down_after_s",
            self.server.gateway_down_after_s,
        )?;
        positive(
            "server.anchor_down_after_s",
            self.server.anchor_down_after_s,
        )?;
        positive("server.anchor_reach_m", self.server.anchor_reach_m)?;
        positive(
            "server.header_read_timeout_s",
            self.server.header_read_timeout_s,
        )?;
        if self.server.header_read_timeout_s > 3_600.0 {
            return Err(invalid(
                "server.header_read_timeout_s",
                "must be at most 3600",
            ));
        }
        for (key, v) in [
            ("server.request_timeout_s", self.server.request_timeout_s),
            ("server.ws_ping_interval_s", self.server.ws_ping_interval_s),
            ("server.ws_pong_timeout_s", self.server.ws_pong_timeout_s),
            ("server.ws_write_timeout_s", self.server.ws_write_timeout_s),
        ] {
            positive(key, v)?;
            if v > 86_400.0 {
                return Err(invalid(key, "must be at most 86400 (a day)"));
            }
        }
        if self.server.ws_pong_timeout_s <= self.server.ws_ping_interval_s {
            return Err(invalid(
                "server.ws_pong_timeout_s",
                "must be longer than server.ws_ping_interval_s (a client answers a ping)",
            ));
        }
        if self.server.max_ws_connections == 0 {
            return Err(invalid("server.max_ws_connections", "must be at least 1"));
        }
        if self.server.max_ws_connections_per_token == 0 {
            return Err(invalid(
                "server.max_ws_connections_per_token",
                "must be at least 1",
            ));
        }
        if self.storage.path.is_empty() {
            return Err(invalid("storage.path", "must not be empty"));
        }
        if let Some(d) = self.storage.retention_days {
            positive("storage.retention_days", d)?;
        }
        positive(
            "storage.checkpoint_interval_s",
            self.storage.checkpoint_interval_s,
        )?;
        if self.storage.journal_path.as_deref() == Some("") {
            return Err(invalid("storage.journal_path", "must not be empty"));
        }
        if let Some(fp) = &self.floorplan {
            if fp.image.is_empty() {
                return Err(invalid("floorplan.image", "must not be empty"));
            }
            validate_floorplan_bounds("floorplan.bounds_m", fp.bounds_m)?;
        }
        if let Some(m) = &self.mqtt {
            m.validate()?;
        }
        validate_webhooks(&self.webhooks)?;
        let mut gw = HashSet::new();
        for (i, g) in self.gateways.iter().enumerate() {
            // The codec's own rule (16 to 64 bytes), so that a key the file accepts is one the
            // server can use: a 65-byte key used to pass here and fail after `listening:`.
            if let Err(e) = belfry_proto::codec::GatewayKey::from_hex(&g.key_hex) {
                return Err(invalid(
                    format!("gateways[{i}].key_hex"),
                    format!("{e} (16 to 64 bytes: 32 to 128 hex digits)"),
                ));
            }
            if !gw.insert(g.id.as_str()) {
                return Err(invalid(format!("gateways[{i}].id"), "duplicate gateway id"));
            }
        }
        if let Some(auth) = &self.auth {
            for (name, list) in [
                ("read_tokens", &auth.read_tokens),
                ("admin_tokens", &auth.admin_tokens),
            ] {
                if let Some(i) = list.iter().position(|t| t.len() < 8) {
                    return Err(invalid(
                        format!("auth.{name}[{i}]"),
                        "tokens need at least 8 characters",
                    ));
                }
                if let Some(i) = list.iter().position(|t| {
                    t.strip_prefix("sha256:")
                        .is_some_and(|h| h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit()))
                }) {
                    return Err(invalid(
                        format!("auth.{name}[{i}]"),
                        "a hashed token is sha256: and 64 hex digits (printf %s TOKEN | sha256sum)",
                    ));
                }
            }
        }
        Ok(())
    }

    /// The anchor with this id.
    #[must_use]
    pub fn anchor(&self, id: &str) -> Option<&Anchor> {
        self.anchors.iter().find(|a| a.id.as_str() == id)
    }
}

/// Validates the `[[zones]]`: each one ([`Zone::validate`]) and their ids (no duplicates).
///
/// # Errors
/// [`ConfigError::Invalid`] naming the bad key (`zones[2].polygon`).
pub fn validate_zones(zones: &[Zone]) -> Result<(), ConfigError> {
    let mut ids = HashSet::new();
    for (i, z) in zones.iter().enumerate() {
        z.validate()
            .map_err(|e| invalid(format!("zones[{i}].{}", e.field()), e.to_string()))?;
        if !ids.insert(z.id.as_str()) {
            return Err(invalid(
                format!("zones[{i}].id"),
                format!("duplicate zone id {:?}", z.id.as_str()),
            ));
        }
    }
    Ok(())
}

/// Validates one anchor; `key` is its prefix (`anchors[2]`).
///
/// # Errors
/// [`ConfigError::Invalid`] naming the bad key.
pub fn validate_anchor(a: &Anchor, key: &str) -> Result<(), ConfigError> {
    if a.position
        .iter()
        .any(|v| !v.is_finite() || v.abs() > belfry_proto::api::MAX_ANCHOR_COORDINATE_M)
    {
        return Err(invalid(
            format!("{key}.position"),
            "must be three finite coordinates in metres, each within +-1e6",
        ));
    }
    if let Some(v) = a.range_variance {
        positive(&format!("{key}.range_variance"), v)?;
    }
    if let Some(v) = a.range_error_m {
        positive(&format!("{key}.range_error_m"), v)?;
    }
    if let Some(v) = a.temperature_c
        && !(-60.0..=90.0).contains(&v)
    {
        return Err(invalid(
            format!("{key}.temperature_c"),
            "must be within -60..90",
        ));
    }
    if let Some(v) = a.frequency_hz {
        positive(&format!("{key}.frequency_hz"), v)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Dims;

    const DESIGN_EXAMPLE: &str = r#"
[[anchors]]
id = "A1"
position = [4.5, 4.5, 0.0]
ranging = "css"

[tracking]
model = "position"
dims = 2
tag_height_m = 0.0
process_noise = 0.01
range_variance = 0.8547
initial_position = [0.0, 0.0]
initial_variance = 1.0
init = "fixed"
scale_correction = true

[tracking.nlos]
method = "etoa"
max_speed_mps = 0.5
window_factor = 4.0

[server]
http_listen = "127.0.0.1:8080"
udp_listen = "127.0.0.1:7700"

[storage]
path = "belfry.db"

[[gateways]]
id = "G1"
key_hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[auth]
read_tokens = ["readtoken1"]
admin_tokens = ["admintoken1"]
"#;

    #[test]
    fn parses_the_design_example() {
        let f = Facility::from_toml(DESIGN_EXAMPLE).unwrap();
        assert_eq!(f.anchors.len(), 1);
        assert_eq!(f.anchors[0].ranging, Ranging::Css);
        assert!(f.tracking.scale_corrected(&f.anchors[0]));
        assert_eq!(f.tracking.dims(), Dims::Two { tag_height_m: 0.0 });
        assert_eq!(f.gateways[0].id.as_str(), "G1");
        assert_eq!(
            f.auth.unwrap().admin_tokens,
            vec!["admintoken1".to_string()]
        );
    }

    #[test]
    fn gateway_keys_of_16_and_64_bytes_are_taken() {
        for bytes in [16, 64] {
            let text = format!("[[gateways]]\nid='G'\nkey_hex='{}'", "ab".repeat(bytes));
            let f = Facility::from_toml(&text).unwrap();
            assert_eq!(f.gateways[0].key_hex.len(), 2 * bytes);
        }
        let err = Facility::from_toml(&format!(
            "[[gateways]]\nid='G'\nkey_hex='{}'",
            "ab".repeat(65)
        ))
        .unwrap_err();
        assert!(err.to_string().contains("65 bytes"), "{err}");
    }

    #[test]
    fn a_floorplan_table_is_parsed_and_its_bounds_checked() {
        let text = format!(
            "{DESIGN_EXAMPLE}\n[floorplan]\nimage = \"plan.png\"\nbounds_m = [0.0, 0.0, 9.0, 9.0]\n"
        );
        let f = Facility::from_toml(&text).unwrap();
        let fp = f.floorplan.unwrap();
        assert_eq!(fp.image, "plan.png");
        assert_eq!(fp.bounds_m, [0.0, 0.0, 9.0, 9.0]);
        let flipped = text.replace("[0.0, 0.0, 9.0, 9.0]", "[9.0, 0.0, 0.0, 9.0]");
        let err = Facility::from_toml(&flipped).unwrap_err();
        assert!(err.to_string().contains("floorplan.bounds_m"), "{err}");
        let unknown = format!("{text}scale = 2\n");
        assert!(Facility::from_toml(&unknown).is_err());
    }

    #[test]
    fn defaults_follow_the_design() {
        let f = Facility::from_toml("").unwrap();
        let t = &f.tracking;
        assert_eq!(
            (t.dims, t.process_noise, t.range_variance),
            (2, 0.01, 0.8547)
        );
        assert_eq!(t.epoch_window_s, 0.05);
        assert_eq!(t.nlos.window_factor, 4.0);
        assert!(f.auth.is_none());
    }

    #[test]
    fn a_profile_lays_its_keys_over_tracking_nested_tables_key_by_key() {
        let f = Facility::from_toml(
            r#"
[tracking]
process_noise = 0.5
tag_height_m = 1.0
[tracking.nlos]
method = "hypotheses"
p_stay_nlos = 0.9
[[tracking.profiles]]
name = "robots"
match = ["R*", "AGV-?"]
model = "odometry"
process_noise = 0.0001
nlos = { p_become_nlos = 0.01 }
odometry = { noise_fraction = 0.01 }
"#,
        )
        .unwrap();
        let r = f.tracking.profile(0).unwrap();
        assert_eq!(r.model, Model::Odometry);
        assert_eq!(r.process_noise, 0.0001);
        // Set by the profile, kept from [tracking], and the default.
        assert_eq!(r.nlos.p_become_nlos, 0.01);
        assert_eq!(r.nlos.p_stay_nlos, 0.9);
        assert_eq!(r.nlos.method, NlosMethod::Hypotheses);
        assert_eq!(r.tag_height_m, 1.0);
        assert_eq!(r.odometry.noise_fraction, 0.01);
        assert_eq!(r.odometry.noise_m, OdometryConfig::default().noise_m);
        assert!(r.profiles.is_empty());
        assert!(f.tracking.profile(1).is_err());
    }

    #[test]
    fn errors_name_the_key() {
        let bad = [
            ("[tracking]\ndims = 4", "tracking.dims"),
            (
                "[tracking]\nrange_variance = -1.0",
                "tracking.range_variance",
            ),
            (
                "[[anchors]]\nid='A'\nposition=[0,0,0]\nranging='css'\n[[anchors]]\nid='A'\nposition=[1,0,0]\nranging='css'",
                "anchors[1].id",
            ),
            (
                "[[anchors]]\nid='A'\nposition=[0,nan,0]\nranging='css'",
                "anchors[0].position",
            ),
            ("[[gateways]]\nid='G'\nkey_hex='xyz'", "gateways[0].key_hex"),
            (
                "[auth]\nread_tokens=['sha256:abcdef012345']",
                "auth.read_tokens[0]",
            ),
            ("[server]\ntls_cert='c.pem'", "server.tls_key"),
            ("[server]\ntls_key='k.pem'", "server.tls_cert"),
            // 15 and 65 bytes: outside what the codec takes.
            (
                "[[gateways]]\nid='G'\nkey_hex='000102030405060708090a0b0c0d0e'",
                "gateways[0].key_hex",
            ),
            (
                concat!(
                    "[[gateways]]\nid='G'\nkey_hex='",
                    "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff",
                    "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff",
                    "00'"
                ),
                "gateways[0].key_hex",
            ),
            (
                "[tracking]\ninitial_position=[1.0]",
                "tracking.initial_position",
            ),
            (
                "[tracking.nlos]\nwindow_sigmas = -1.0",
                "tracking.nlos.window_sigmas",
            ),
            (
                "[tracking.nlos.excess_m]\nuwb = [2.0, 0.3]",
                "tracking.nlos.excess_m.uwb",
            ),
            (
                "[tracking.nlos]\np_stay_nlos = 1.0",
                "tracking.nlos.p_stay_nlos",
            ),
            (
                "[tracking.nlos]\nmax_hypothesis_links = 9",
                "tracking.nlos.max_hypothesis_links",
            ),
            (
                "[server]\nws_ping_interval_s = 30.0\nws_pong_timeout_s = 20.0",
                "server.ws_pong_timeout_s",
            ),
            (
                "[server]\nrequest_timeout_s = 0.0",
                "server.request_timeout_s",
            ),
            (
                "[[tracking.profiles]]\nname = 'r'\nmatch = ['R*']\nprocess_noise = -1.0",
                "tracking.profiles[0].process_noise",
            ),
            (
                "[[tracking.profiles]]\nname = 'r'\nmatch = ['R*']\nodometry = { noise_m = -1.0 }",
                "tracking.profiles[0].odometry.noise_m",
            ),
            (
                "[[tracking.profiles]]\nname = 'r'\nmatch = ['R[']",
                "tracking.profiles[0].match[0]",
            ),
            ("[[tracking.profiles]]\nname = 'r'", "tracking.profiles[0]"),
            (
                "[[tracking.profiles]]\nname = 'r'\nmatch = ['R*']\nproces_noise = 1.0",
                "tracking.profiles[0]",
            ),
            (
                "[[tracking.profiles]]\nname = 'r'\nmatch = ['R*']\n[[tracking.profiles]]\nname = 'r'\nmatch = ['C*']",
                "tracking.profiles[1].name",
            ),
        ];
        for (text, key) in bad {
            match Facility::from_toml(text) {
                Err(ConfigError::Invalid { key: k, .. }) => assert_eq!(k, key, "{text}"),
                other => panic!("{text}: {other:?}"),
            }
        }
        let e = Facility::from_toml("[tracking]\nproces_noise = 1.0").unwrap_err();
        assert!(e.to_string().contains("proces_noise"), "{e}");
        let e = Facility::from_toml(
            "[[anchors]]\nid='A'\nposition=[0,0,0]\nranging='css'\nrange_varaince=0.1",
        )
        .unwrap_err();
        assert!(e.to_string().contains("range_varaince"), "{e}");
        let e = Facility::from_toml("[[anchors]]\nid='A'\nposition=[0,0,0]\nranging='sonar'")
            .unwrap_err();
        assert!(e.to_string().contains("sonar"), "{e}");
        let e = Facility::from_toml("[tracking.nlos]\netoa_window = \"previous\"").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("etoa_window") && msg.contains("previous"),
            "{msg}"
        );
    }

    #[test]
    fn zones_and_the_site_are_parsed_and_checked() {
        // A file without them still loads, with the default site.
        let f = Facility::from_toml(DESIGN_EXAMPLE).unwrap();
        assert_eq!(f.facility.site, "default");
        assert!(f.zones.is_empty());
        let text = format!(
            r##"{DESIGN_EXAMPLE}
[facility]
site = "plant_7-north"

[[zones]]
id = "dock"
name = "Loading dock"
polygon = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]
dwell_s = 30.0
colour = "#3366ff"

[[zones]]
id = "mezzanine"
name = "Mezzanine"
polygon = [[5, 0], [9, 0], [9, 9]]
z_min_m = 2.5
kind = "restricted"
"##
        );
        let f = Facility::from_toml(&text).unwrap();
        assert_eq!(f.facility.site, "plant_7-north");
        assert_eq!(f.zones.len(), 2);
        assert_eq!(f.zones[0].polygon[2], [4.0, 3.0]);
        assert_eq!(f.zones[0].dwell_s, Some(30.0));
        assert_eq!(f.zones[1].z_min_m, Some(2.5));
        assert_eq!(f.zones[1].kind.as_deref(), Some("restricted"));
        let bad = [
            (text.replace("plant_7-north", "plant/7"), "facility.site"),
            (text.replace("plant_7-north", ""), "facility.site"),
            (
                text.replace("plant_7-north", &"s".repeat(65)),
                "facility.site",
            ),
            (text.replace("\"mezzanine\"", "\"dock\""), "zones[1].id"),
            (
                text.replace("[9, 0], [9, 9]", "[9, 9], [9, 0], [5, 9]"),
                "zones[1].polygon",
            ),
            (
                text.replace("dwell_s = 30.0", "dwell_s = -1.0"),
                "zones[0].dwell_s",
            ),
            (text.replace("#3366ff", "blue"), "zones[0].colour"),
        ];
        for (text, key) in bad {
            match Facility::from_toml(&text) {
                Err(ConfigError::Invalid { key: k, .. }) => assert_eq!(k, key),
                other => panic!("{key}: {other:?}"),
            }
        }
        let e = Facility::from_toml(&text.replace("dwell_s = 30.0", "dwel_s = 30.0")).unwrap_err();
        assert!(e.to_string().contains("dwel_s"), "{e}");
        let e = Facility::from_toml(&text.replace("[facility]", "[facility]\nsite_name = 'x'"))
            .unwrap_err();
        assert!(e.to_string().contains("site_name"), "{e}");
    }

    #[test]
    fn etoa_window_defaults_to_predicted_and_parses_published() {
        let t = Facility::from_toml("").unwrap().tracking;
        assert_eq!(t.nlos.etoa_window, EtoaWindow::Predicted);
        assert_eq!(t.nlos.window_sigmas, 3.0);
        let t = Facility::from_toml("[tracking.nlos]\netoa_window = \"published\"")
            .unwrap()
            .tracking;
        assert_eq!(t.nlos.etoa_window, EtoaWindow::Published);
    }
}
