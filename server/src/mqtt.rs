//! Publishing to an MQTT broker (`[mqtt]`): owns the broker connection and what is queued for
//! it. Positions come from the pipeline's stream (the very JSON a WebSocket subscriber gets)
//! and go to `{prefix}/{site}/tags/{tag}/position`; events to `{prefix}/{site}/events/{kind}`.
//!
//! The connection is rumqttc's event loop, driven by a task of its own that reconnects with
//! backoff; messages wait in rumqttc's bounded request queue (`mqtt.buffer`) while the broker
//! is away, and beyond it are dropped and counted: a broker outage costs positions, never
//! the server's memory or its pipeline (the pipeline never waits for the broker).

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use belfry_core::config::MqttConfig;
use bytes::Bytes;
use rumqttc::{AsyncClient, ClientError, Event, MqttOptions, Packet, QoS, Transport};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::metrics::{MQTT_CONNECTED, MQTT_DROPPED_TOTAL, MQTT_PUBLISHED_TOTAL, REASON};
use crate::pipeline::{EventItem, StreamItem};

/// What the publisher reads.
#[derive(Debug)]
pub struct Sources {
    /// The pipeline's estimates.
    pub positions: broadcast::Receiver<Arc<StreamItem>>,
    /// The zone engines' events.
    pub events: Option<broadcast::Receiver<Arc<EventItem>>>,
}

fn qos(q: u8) -> QoS {
    if q == 0 {
        QoS::AtMostOnce
    } else {
        QoS::AtLeastOnce
    }
}

/// The rumqttc options of `config` for `site` (`ca_cert` already resolved against the
/// facility file's directory).
///
/// # Errors
/// A bad url, or a CA file that cannot be read.
pub fn options(config: &MqttConfig, site: &str) -> anyhow::Result<MqttOptions> {
    let broker = config.broker()?;
    let id = config
        .client_id
        .clone()
        .unwrap_or_else(|| format!("belfry-{site}"));
    let mut o = MqttOptions::new(id, broker.host.clone(), broker.port);
    o.set_keep_alive(Duration::from_secs_f64(config.keep_alive_s));
    // Positions are superseded quickly and events carry their own time: no session state
    // on the broker to replay after a long absence.
    o.set_clean_session(true);
    if let (Some(u), Some(p)) = (&config.username, &config.password) {
        o.set_credentials(u.clone(), p.clone());
    }
    if broker.tls {
        o.set_transport(Transport::tls_with_config(
            rumqttc::TlsConfiguration::Rustls(Arc::new(tls_config(config.ca_cert.as_deref())?)),
        ));
    }
    Ok(o)
}

/// rustls on ring (as the HTTPS side) trusting `ca_cert`, or the system's roots (also the
/// webhooks' client).
pub(crate) fn tls_config(ca_cert: Option<&str>) -> anyhow::Result<rustls::ClientConfig> {
    use rustls_pki_types::CertificateDer;
    use rustls_pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    match ca_cert {
        Some(path) => {
            let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(path)
                .with_context(|| format!("mqtt.ca_cert {path}"))?
                .collect::<Result<_, _>>()
                .with_context(|| format!("mqtt.ca_cert {path}: not PEM"))?;
            anyhow::ensure!(!certs.is_empty(), "mqtt.ca_cert {path}: no certificate");
            for c in certs {
                roots.add(c).context("mqtt.ca_cert")?;
            }
        }
        None => {
            let found = rustls_native_certs::load_native_certs();
            roots.add_parsable_certificates(found.certs);
        }
    }
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    Ok(rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()?
        .with_root_certificates(roots)
        .with_no_client_auth())
}

/// Publishes until `cancel`. Never returns an error: a broker that cannot be reached is
/// retried (and logged), the server runs on.
pub async fn run(
    config: MqttConfig,
    options: MqttOptions,
    site: String,
    mut sources: Sources,
    cancel: CancellationToken,
) {
    let (client, mut eventloop) = AsyncClient::new(options, config.buffer);
    metrics::gauge!(MQTT_CONNECTED).set(0.0);
    // Its own token: the driver outlives `cancel` long enough to send the disconnect.
    let driver_cancel = CancellationToken::new();
    let stop_driver = driver_cancel.clone();
    let url = config.url.clone();
    // The event loop: connects, sends what the client queued, reconnects with backoff.
    let driver = tokio::spawn(async move {
        let mut backoff = Duration::from_millis(200);
        let mut failures: u64 = 0;
        loop {
            let polled = tokio::select! {
                () = driver_cancel.cancelled() => break,
                p = eventloop.poll() => p,
            };
            match polled {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    tracing::info!(%url, "MQTT broker connected");
                    metrics::gauge!(MQTT_CONNECTED).set(1.0);
                    backoff = Duration::from_millis(200);
                    failures = 0;
                }
                Ok(Event::Outgoing(rumqttc::Outgoing::Disconnect)) => break,
                Ok(_) => {}
                Err(e) => {
                    metrics::gauge!(MQTT_CONNECTED).set(0.0);
                    failures += 1;
                    // The 1st, 2nd, 4th, ... failure in a row: an absent broker must not
                    // flood the log.
                    if failures.is_power_of_two() {
                        tracing::warn!(%url, error = %e, failures, "MQTT broker unreachable; retrying");
                    }
                    tokio::select! {
                        () = driver_cancel.cancelled() => break,
                        () = tokio::time::sleep(backoff) => {}
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(10));
                }
            }
        }
    });
    let prefix = format!("{}/{site}", config.topic_prefix);
    let (pos_qos, ev_qos) = (qos(config.qos), qos(config.events_qos));
    let publish = |topic: String, q: QoS, payload: &Bytes| match client.try_publish(
        topic,
        q,
        false,
        payload.to_vec(),
    ) {
        Ok(()) => metrics::counter!(MQTT_PUBLISHED_TOTAL).increment(1),
        Err(ClientError::TryRequest(_) | ClientError::Request(_)) => {
            metrics::counter!(MQTT_DROPPED_TOTAL, REASON => "buffer_full").increment(1);
        }
    };
    let mut events = sources.events.take();
    loop {
        tokio::select! {
            () = cancel.cancelled() => break,
            r = sources.positions.recv(), if config.positions => match r {
                Ok(item) => publish(
                    format!("{prefix}/tags/{}/position", item.tag),
                    pos_qos,
                    &item.json,
                ),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    metrics::counter!(MQTT_DROPPED_TOTAL, REASON => "lagged").increment(n);
                }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            r = next_event(&mut events), if config.events => match r {
                Ok(ev) => publish(format!("{prefix}/events/{}", ev.kind()), ev_qos, &ev.json),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    metrics::counter!(MQTT_DROPPED_TOTAL, REASON => "lagged").increment(n);
                }
                Err(broadcast::error::RecvError::Closed) => events = None,
            },
        }
    }
    // What is queued gets a moment to go out, then the connection is closed cleanly.
    let _ = tokio::time::timeout(Duration::from_secs(2), client.disconnect()).await;
    let mut driver = driver;
    if tokio::time::timeout(Duration::from_secs(2), &mut driver)
        .await
        .is_err()
    {
        stop_driver.cancel();
        let _ = driver.await;
    }
    metrics::gauge!(MQTT_CONNECTED).set(0.0);
}

/// The next event, or never when there is no event source.
async fn next_event(
    events: &mut Option<broadcast::Receiver<Arc<EventItem>>>,
) -> Result<Arc<EventItem>, broadcast::error::RecvError> {
    match events {
        Some(rx) => rx.recv().await,
        None => std::future::pending().await,
    }
}
