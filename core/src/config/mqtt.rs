//! `[mqtt]`: publishing positions and events to an MQTT broker (the server's `mqtt` module
//! does the publishing; this owns the keys, their defaults and their validation).

use serde::{Deserialize, Serialize};

use super::{ConfigError, invalid, positive};

/// `[mqtt]`: where and how positions and events are published. Topics are
/// `{topic_prefix}/{site}/tags/{tag}/position` and `{topic_prefix}/{site}/events/{kind}`,
/// payloads the WebSocket stream's messages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MqttConfig {
    /// The broker: `mqtt://host[:port]` (1883 by default) or `mqtts://host[:port]` (TLS,
    /// 8883 by default).
    pub url: String,
    /// The MQTT client id; default `belfry-{site}`. Two servers must not share one (the
    /// broker disconnects the older).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_id: Option<String>,
    /// User name for the broker's password authentication (with `password`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub username: Option<String>,
    /// Password for `username`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub password: Option<String>,
    /// QoS of position messages: 0 (at most once, the default: a position is superseded a
    /// tenth of a second later) or 1 (at least once).
    #[serde(default)]
    pub qos: u8,
    /// QoS of event messages: 0 or 1 (default: an enter or a lost tag is worth a retry).
    #[serde(default = "one")]
    pub events_qos: u8,
    /// Publish positions.
    #[serde(default = "yes")]
    pub positions: bool,
    /// Publish events.
    #[serde(default = "yes")]
    pub events: bool,
    /// The first topic level.
    #[serde(default = "prefix")]
    pub topic_prefix: String,
    /// Messages held while the broker is away (or slower than the positions come): beyond
    /// it new ones are dropped and counted, so a broker outage never grows the server.
    #[serde(default = "buffer")]
    pub buffer: usize,
    /// Seconds between keep-alive pings (at least 5).
    #[serde(default = "keep_alive")]
    pub keep_alive_s: f64,
    /// With `mqtts://`: a PEM file of the CAs to trust (relative to the facility file);
    /// default the system's roots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ca_cert: Option<String>,
}

fn one() -> u8 {
    1
}
fn yes() -> bool {
    true
}
fn prefix() -> String {
    "belfry".into()
}
fn buffer() -> usize {
    10_000
}
fn keep_alive() -> f64 {
    30.0
}

/// A broker address from `mqtt.url`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BrokerAddr {
    /// Host name or address (IPv6 without its brackets).
    pub host: String,
    /// Port.
    pub port: u16,
    /// `mqtts://`.
    pub tls: bool,
}

impl MqttConfig {
    /// The broker's address.
    ///
    /// # Errors
    /// Not `mqtt://host[:port]` or `mqtts://host[:port]`.
    pub fn broker(&self) -> Result<BrokerAddr, ConfigError> {
        let bad = |why: &str| invalid("mqtt.url", format!("{why}, is {:?}", self.url));
        let (tls, rest) = if let Some(r) = self.url.strip_prefix("mqtt://") {
            (false, r)
        } else if let Some(r) = self.url.strip_prefix("mqtts://") {
            (true, r)
        } else {
            return Err(bad("must start with mqtt:// or mqtts://"));
        };
        let rest = rest.strip_suffix('/').unwrap_or(rest);
        if rest.contains(['/', '@', '?', '#']) {
            return Err(bad(
                "must be scheme://host[:port] (credentials go in username/password)",
            ));
        }
        let (host, port) = if let Some(v6) = rest.strip_prefix('[') {
            let (h, after) = v6.split_once(']').ok_or_else(|| bad("unclosed ["))?;
            (h, after.strip_prefix(':'))
        } else {
            match rest.rsplit_once(':') {
                Some((h, p)) => (h, Some(p)),
                None => (rest, None),
            }
        };
        if host.is_empty() {
            return Err(bad("has no host"));
        }
        let port = match port {
            None => {
                if tls {
                    8883
                } else {
                    1883
                }
            }
            Some(p) => p
                .parse::<u16>()
                .ok()
                .filter(|p| *p > 0)
                .ok_or_else(|| bad("has a port that is not 1-65535"))?,
        };
        Ok(BrokerAddr {
            host: host.to_owned(),
            port,
            tls,
        })
    }

    /// Checks every key.
    ///
    /// # Errors
    /// The first key that is wrong.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.broker()?;
        for (key, q) in [("mqtt.qos", self.qos), ("mqtt.events_qos", self.events_qos)] {
            if q > 1 {
                return Err(invalid(key, format!("must be 0 or 1, is {q}")));
            }
        }
        if self.username.is_some() != self.password.is_some() {
            return Err(invalid(
                "mqtt.username",
                "username and password go together",
            ));
        }
        if let Some(id) = &self.client_id
            && (id.is_empty() || id.len() > 64)
        {
            return Err(invalid("mqtt.client_id", "must be 1-64 bytes"));
        }
        // A topic level: no wildcards, no separators, not empty.
        if self.topic_prefix.is_empty()
            || self.topic_prefix.len() > 64
            || self.topic_prefix.contains(['/', '+', '#', '\0'])
        {
            return Err(invalid(
                "mqtt.topic_prefix",
                "must be 1-64 bytes without / + # (one topic level)",
            ));
        }
        if self.buffer == 0 || self.buffer > 10_000_000 {
            return Err(invalid("mqtt.buffer", "must be 1 to 10,000,000 messages"));
        }
        positive("mqtt.keep_alive_s", self.keep_alive_s)?;
        if !(5.0..=3_600.0).contains(&self.keep_alive_s) {
            return Err(invalid("mqtt.keep_alive_s", "must be 5 to 3600 s"));
        }
        if self.ca_cert.is_some() && !self.broker()?.tls {
            return Err(invalid("mqtt.ca_cert", "needs an mqtts:// url"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_url(url: &str) -> MqttConfig {
        toml::from_str(&format!("url = {url:?}")).unwrap()
    }

    #[test]
    fn broker_addresses_and_their_default_ports() {
        let b = with_url("mqtt://broker.local").broker().unwrap();
        assert_eq!(
            (b.host.as_str(), b.port, b.tls),
            ("broker.local", 1883, false)
        );
        let b = with_url("mqtts://10.0.0.5").broker().unwrap();
        assert_eq!((b.host.as_str(), b.port, b.tls), ("10.0.0.5", 8883, true));
        let b = with_url("mqtt://127.0.0.1:18830/").broker().unwrap();
        assert_eq!((b.host.as_str(), b.port), ("127.0.0.1", 18830));
        let b = with_url("mqtts://[::1]:8884").broker().unwrap();
        assert_eq!((b.host.as_str(), b.port, b.tls), ("::1", 8884, true));
        for bad in [
            "tcp://h:1883",
            "mqtt://",
            "mqtt://h:0",
            "mqtt://h:70000",
            "mqtt://user:pw@h",
            "mqtt://h/topic",
            "mqtt://[::1",
        ] {
            assert!(with_url(bad).validate().is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn defaults_and_refusals() {
        let c = with_url("mqtt://h");
        assert_eq!((c.qos, c.events_qos, c.buffer), (0, 1, 10_000));
        assert!(c.positions && c.events);
        assert_eq!(c.topic_prefix, "belfry");
        c.validate().unwrap();
        let bad = |extra: &str| {
            let c: MqttConfig = toml::from_str(&format!("url = \"mqtt://h\"\n{extra}")).unwrap();
            c.validate().unwrap_err().to_string()
        };
        assert!(bad("qos = 2").contains("mqtt.qos"));
        assert!(bad("events_qos = 2").contains("mqtt.events_qos"));
        assert!(bad("username = \"u\"").contains("together"));
        assert!(bad("topic_prefix = \"a/b\"").contains("topic_prefix"));
        assert!(bad("topic_prefix = \"#\"").contains("topic_prefix"));
        assert!(bad("buffer = 0").contains("mqtt.buffer"));
        assert!(bad("keep_alive_s = 1.0").contains("keep_alive_s"));
        assert!(bad("ca_cert = \"ca.pem\"").contains("mqtts"));
        assert!(toml::from_str::<MqttConfig>("url = \"mqtt://h\"\nqso = 1").is_err());
    }
}
