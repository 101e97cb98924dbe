//! `[[webhooks]]`: sending events to HTTP receivers (the server's `webhooks` module does the
//! sending; this owns the keys, their defaults and their validation).
//!
//! A webhook is a URL, an HMAC key and a filter on the events. Core only checks what can be
//! checked without the network: the scheme and the shape of the URL (the server parses it in
//! full before it listens), the ids in the filters, and the bounds of the timings.

use std::fmt;

use belfry_proto::api::EventKind;
use belfry_proto::ids::validate_id;
use serde::{Deserialize, Serialize};

use super::{ConfigError, invalid, positive};

/// Most entries in one of a webhook's filter lists (`tags`, `zones`): each is one bound
/// parameter of the webhook's event query, and a list longer than this is a job for the
/// receiver's own filter.
pub const MAX_WEBHOOK_FILTER_IDS: usize = 1_000;

/// Longest `timeout_s` taken: a receiver that needs longer than this to answer one small
/// POST should queue the work and answer at once.
pub const MAX_WEBHOOK_TIMEOUT_S: f64 = 300.0;

/// Longest `max_backoff_s` taken (a day): a longer pause between retries would hide an
/// outage from the receiver's side for longer than anyone watches it.
pub const MAX_WEBHOOK_BACKOFF_S: f64 = 86_400.0;

/// One `[[webhooks]]` entry: every stored event that passes the filter is POSTed to `url`,
/// one event per request, in the order the events were stored, signed with `secret`.
///
/// `Debug` leaves the secret out, so a logged configuration does not leak the key.
#[derive(Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebhookConfig {
    /// Names the webhook in metrics, logs and the delivery cursor stored in the database
    /// (`webhook_cursors`): the same id after a restart continues where it stopped.
    pub id: String,
    /// The receiver: `http://` or `https://` (system roots), with a host.
    pub url: String,
    /// The HMAC-SHA256 key of the `X-Belfry-Signature` header (its UTF-8 bytes).
    pub secret: String,
    /// Event kinds to send; absent: every kind.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kinds: Option<Vec<EventKind>>,
    /// Only events of these tags (events without a tag, such as `anchor_down`, are then not
    /// sent); absent: every tag.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tags: Option<Vec<String>>,
    /// Only events of these zones (so only `enter`, `exit` and `dwell`); absent: any zone
    /// or none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zones: Option<Vec<String>>,
    /// Seconds one POST may take, from connecting to the response's head.
    #[serde(default = "timeout")]
    pub timeout_s: f64,
    /// The longest wait between two attempts at the same event, seconds: the wait starts at
    /// 1 s and doubles after each failure up to this.
    #[serde(default = "max_backoff")]
    pub max_backoff_s: f64,
}

fn timeout() -> f64 {
    5.0
}
fn max_backoff() -> f64 {
    300.0
}

impl fmt::Debug for WebhookConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("WebhookConfig")
            .field("id", &self.id)
            .field("url", &self.url)
            .field("secret", &"<redacted>")
            .field("kinds", &self.kinds)
            .field("tags", &self.tags)
            .field("zones", &self.zones)
            .field("timeout_s", &self.timeout_s)
            .field("max_backoff_s", &self.max_backoff_s)
            .finish()
    }
}

impl WebhookConfig {
    /// Checks every key; `key` is the entry's prefix (`webhooks[2]`).
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad key (`webhooks[2].url`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        validate_id(&self.id).map_err(|e| invalid(format!("{key}.id"), e.to_string()))?;
        validate_url(&self.url).map_err(|why| {
            invalid(
                format!("{key}.url"),
                format!("{why}, is {:?}", redact_userinfo(&self.url)),
            )
        })?;
        if self.secret.is_empty() {
            return Err(invalid(
                format!("{key}.secret"),
                "must not be empty (the HMAC key receivers verify the signature with)",
            ));
        }
        if self.kinds.as_ref().is_some_and(Vec::is_empty) {
            return Err(invalid(
                format!("{key}.kinds"),
                "an empty list sends nothing; leave the key out to send every kind",
            ));
        }
        for (name, list) in [("tags", &self.tags), ("zones", &self.zones)] {
            let Some(list) = list else { continue };
            if list.is_empty() {
                return Err(invalid(
                    format!("{key}.{name}"),
                    format!("an empty list sends nothing; leave the key out for every {name}"),
                ));
            }
            if list.len() > MAX_WEBHOOK_FILTER_IDS {
                return Err(invalid(
                    format!("{key}.{name}"),
                    format!("at most {MAX_WEBHOOK_FILTER_IDS} ids, has {}", list.len()),
                ));
            }
            for (i, id) in list.iter().enumerate() {
                validate_id(id)
                    .map_err(|e| invalid(format!("{key}.{name}[{i}]"), e.to_string()))?;
            }
        }
        let timeout_key = format!("{key}.timeout_s");
        positive(&timeout_key, self.timeout_s)?;
        if self.timeout_s > MAX_WEBHOOK_TIMEOUT_S {
            return Err(invalid(
                timeout_key,
                format!("must be at most {MAX_WEBHOOK_TIMEOUT_S} s"),
            ));
        }
        let backoff_key = format!("{key}.max_backoff_s");
        if !(self.max_backoff_s.is_finite()
            && (1.0..=MAX_WEBHOOK_BACKOFF_S).contains(&self.max_backoff_s))
        {
            return Err(invalid(
                backoff_key,
                format!(
                    "must be 1 to {MAX_WEBHOOK_BACKOFF_S} s (the first retry waits 1 s), is {}",
                    self.max_backoff_s
                ),
            ));
        }
        Ok(())
    }
}

/// Why `url` is not `http[s]://host[:port][/path][?query]`.
fn validate_url(url: &str) -> Result<(), &'static str> {
    let rest = url
        .strip_prefix("http://")
        .or_else(|| url.strip_prefix("https://"))
        .ok_or("must start with http:// or https://")?;
    if url.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err("must not contain spaces or control characters");
    }
    if url.contains('#') {
        return Err("must not have a #fragment (it is never sent)");
    }
    let authority = rest.split(['/', '?']).next().unwrap_or_default();
    let host_port = authority.rsplit_once('@').map_or(authority, |(_, h)| h);
    let host = if let Some(v6) = host_port.strip_prefix('[') {
        v6.split_once(']').ok_or("has an unclosed [")?.0
    } else {
        host_port.split(':').next().unwrap_or_default()
    };
    if host.is_empty() {
        return Err("has no host");
    }
    Ok(())
}

/// `url` with any `user:password@` replaced, for error messages.
fn redact_userinfo(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    let end = rest.find(['/', '?']).unwrap_or(rest.len());
    match rest[..end].rsplit_once('@') {
        Some((_, host)) => format!("{scheme}://***@{host}{}", &rest[end..]),
        None => url.to_owned(),
    }
}

/// Validates the `[[webhooks]]`: each one and their ids (no duplicates, since the id keys
/// the stored delivery cursor).
///
/// # Errors
/// [`ConfigError::Invalid`] naming the bad key (`webhooks[1].id`).
pub fn validate_webhooks(hooks: &[WebhookConfig]) -> Result<(), ConfigError> {
    let mut ids = std::collections::HashSet::new();
    for (i, w) in hooks.iter().enumerate() {
        let key = format!("webhooks[{i}]");
        w.validate(&key)?;
        if !ids.insert(w.id.as_str()) {
            return Err(invalid(
                format!("{key}.id"),
                format!(
                    "duplicate webhook id {:?} (it keys the delivery cursor)",
                    w.id
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Facility;

    const BASE: &str = r#"
[[webhooks]]
id = "wms"
url = "https://wms.example.com/belfry/events"
secret = "s3cret"
"#;

    #[test]
    fn webhooks_defaults_and_filters_parse() {
        let f = Facility::from_toml(BASE).unwrap();
        let w = &f.webhooks[0];
        assert_eq!((w.timeout_s, w.max_backoff_s), (5.0, 300.0));
        assert_eq!((&w.kinds, &w.tags, &w.zones), (&None, &None, &None));
        let f = Facility::from_toml(&format!(
            "{BASE}kinds = [\"enter\", \"exit\", \"anchor_down\"]\ntags = [\"R1\", \"C-07\"]\nzones = [\"dock\"]\ntimeout_s = 2.5\nmax_backoff_s = 1\n[[webhooks]]\nid = \"bms\"\nurl = \"http://10.0.0.5:8080\"\nsecret = \"k\"\n"
        ))
        .unwrap();
        let w = &f.webhooks[0];
        assert_eq!(
            w.kinds.as_deref(),
            Some(&[EventKind::Enter, EventKind::Exit, EventKind::AnchorDown][..])
        );
        assert_eq!(w.tags.as_ref().unwrap(), &["R1", "C-07"]);
        assert_eq!((w.timeout_s, w.max_backoff_s), (2.5, 1.0));
        assert_eq!(f.webhooks[1].url, "http://10.0.0.5:8080");
        // Debug never shows the key.
        let dbg = format!("{w:?}");
        assert!(!dbg.contains("s3cret") && dbg.contains("redacted"), "{dbg}");
    }

    #[test]
    fn webhooks_errors_name_the_key() {
        let bad = [
            (BASE.replace("wms\"", "w m s\""), "webhooks[0].id"),
            (BASE.replace("https://wms", "ftp://wms"), "webhooks[0].url"),
            (
                BASE.replace("https://wms.example.com", "https://"),
                "webhooks[0].url",
            ),
            (BASE.replace("/belfry/events", "/a b"), "webhooks[0].url"),
            (BASE.replace("/belfry/events", "/x#frag"), "webhooks[0].url"),
            (BASE.replace("wms.example.com", "[::1"), "webhooks[0].url"),
            (BASE.replace("s3cret", ""), "webhooks[0].secret"),
            (format!("{BASE}kinds = []"), "webhooks[0].kinds"),
            (format!("{BASE}tags = []"), "webhooks[0].tags"),
            (
                format!("{BASE}tags = [\"R1\", \"R/2\"]"),
                "webhooks[0].tags[1]",
            ),
            (format!("{BASE}zones = [\"\"]"), "webhooks[0].zones[0]"),
            (format!("{BASE}timeout_s = 0"), "webhooks[0].timeout_s"),
            (format!("{BASE}timeout_s = 301"), "webhooks[0].timeout_s"),
            (
                format!("{BASE}max_backoff_s = 0.5"),
                "webhooks[0].max_backoff_s",
            ),
            (
                format!("{BASE}max_backoff_s = 1e9"),
                "webhooks[0].max_backoff_s",
            ),
            (format!("{BASE}{BASE}"), "webhooks[1].id"),
        ];
        for (text, key) in bad {
            match Facility::from_toml(&text) {
                Err(ConfigError::Invalid { key: k, .. }) => assert_eq!(k, key, "{text}"),
                other => panic!("{key}: {other:?}"),
            }
        }
        let many: Vec<String> = (0..=MAX_WEBHOOK_FILTER_IDS)
            .map(|i| format!("\"T{i}\""))
            .collect();
        match Facility::from_toml(&format!("{BASE}tags = [{}]", many.join(","))) {
            Err(ConfigError::Invalid { key, .. }) => assert_eq!(key, "webhooks[0].tags"),
            other => panic!("{other:?}"),
        }
        // Unknown keys and kinds are parse errors that name them.
        let e = Facility::from_toml(&format!("{BASE}secrt = \"x\"")).unwrap_err();
        assert!(e.to_string().contains("secrt"), "{e}");
        let e = Facility::from_toml(&format!("{BASE}kinds = [\"entered\"]")).unwrap_err();
        assert!(e.to_string().contains("entered"), "{e}");
        // A missing secret, too.
        let e = Facility::from_toml("[[webhooks]]\nid = \"w\"\nurl = \"http://h\"").unwrap_err();
        assert!(e.to_string().contains("secret"), "{e}");
    }

    #[test]
    fn webhooks_urls_with_credentials_are_redacted_in_errors() {
        let text = BASE.replace(
            "https://wms.example.com/belfry/events",
            "https://user:pw@/x",
        );
        let e = Facility::from_toml(&text).unwrap_err().to_string();
        assert!(e.contains("no host") && !e.contains("pw"), "{e}");
        for ok in [
            "http://127.0.0.1:9000/hook",
            "https://[::1]:8443",
            "http://user:pw@host/p?q=1",
            "https://host?x",
        ] {
            assert!(validate_url(ok).is_ok(), "{ok}");
        }
    }
}
