//! The HTTP accept loop: owns the listening socket and every connection's task. It is what
//! `axum::serve` does, plus what a server on a shared network needs and `axum::serve` does
//! not offer: a deadline for a request's headers (slowloris: connections that send headers a
//! byte at a time were held open for as long as they liked) and a cap on open connections
//! (each holds a file descriptor; with a low limit `/healthz` became unreachable), overall
//! and per client address (one host holding every slot locked every other client out until
//! its connections timed out).

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::Request;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tokio_util::either::Either;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

/// Limits of the accept loop (`[server]` `header_read_timeout_s`, `max_http_connections`)
/// and its TLS (`tls_cert`, `tls_key`).
#[derive(Debug, Clone)]
pub struct ServeLimits {
    /// A request's headers must be complete this long after its first byte (HTTP/1).
    pub header_read_timeout: Duration,
    /// Open connections at once (WebSocket streams included); the next one is closed at once.
    pub max_connections: usize,
    /// Open connections at once from one client address (`max_http_connections_per_client`).
    pub max_connections_per_client: usize,
    /// How long open connections get to finish at shutdown.
    pub shutdown_grace: Duration,
    /// HTTPS: the handshake runs first (within `header_read_timeout`).
    pub tls: Option<Tls>,
}

/// The server's TLS configuration, ready to accept (see [`tls_acceptor`]).
#[derive(Clone)]
pub struct Tls(tokio_rustls::TlsAcceptor);

impl std::fmt::Debug for Tls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Tls(..)")
    }
}

/// The server's TLS configuration from a PEM certificate chain and key (rustls on ring, as
/// the client; HTTP/2 and HTTP/1.1 offered by ALPN).
///
/// # Errors
/// A file that cannot be read, holds no certificate or key, or a key that does not fit.
pub fn tls_acceptor(cert_path: &str, key_path: &str) -> anyhow::Result<Tls> {
    use anyhow::Context;
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert_path)
        .with_context(|| format!("server.tls_cert {cert_path}"))?
        .collect::<Result<_, _>>()
        .with_context(|| format!("server.tls_cert {cert_path}: not PEM"))?;
    anyhow::ensure!(
        !certs.is_empty(),
        "server.tls_cert {cert_path}: no BEGIN CERTIFICATE block"
    );
    let key = PrivateKeyDer::from_pem_file(key_path)
        .with_context(|| format!("server.tls_key {key_path}: no private key in PEM"))?;
    // ring, as the client (client/src/tls.rs says why).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .context("server.tls_cert and server.tls_key do not make a certificate")?;
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(Tls(tokio_rustls::TlsAcceptor::from(Arc::new(config))))
}

/// Open connections per client address; a [`ClientPermit`] gives its slot back when dropped.
#[derive(Debug, Default)]
struct ClientSlots {
    open: Mutex<HashMap<IpAddr, usize>>,
}

/// One open connection of a client address.
struct ClientPermit {
    slots: Arc<ClientSlots>,
    ip: IpAddr,
}

impl ClientSlots {
    /// A slot for `ip` when it has fewer than `max` open.
    fn try_acquire(self: &Arc<Self>, ip: IpAddr, max: usize) -> Option<ClientPermit> {
        let mut open = self
            .open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let n = open.entry(ip).or_insert(0);
        if *n >= max {
            return None;
        }
        *n += 1;
        Some(ClientPermit {
            slots: Arc::clone(self),
            ip,
        })
    }
}

impl Drop for ClientPermit {
    fn drop(&mut self) {
        let mut open = self
            .slots
            .open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        // The entry goes with the last connection: the map holds open clients only.
        if let Some(n) = open.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.ip);
            }
        }
    }
}

/// The client address a per-client cap counts: an IPv4 address, or an IPv6 address mapped
/// from one, as itself; other IPv6 addresses by their /64 (one host picks any address of
/// its /64 at will).
fn client_key(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V4(_) => ip,
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => {
                let s = v6.segments();
                IpAddr::V6(std::net::Ipv6Addr::new(s[0], s[1], s[2], s[3], 0, 0, 0, 0))
            }
        },
    }
}

/// Serves `app` on `listener` until `cancel`, then lets open connections finish (bounded by
/// `limits.shutdown_grace`).
///
/// # Errors
/// None so far: accept errors (e.g. out of file descriptors) are logged and retried.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ServeLimits,
    cancel: CancellationToken,
) -> anyhow::Result<()> {
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    // CONNECT for WebSockets over HTTP/2, as axum::serve has it.
    builder.http2().enable_connect_protocol();
    let builder = Arc::new(builder);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let graceful = GracefulShutdown::new();
    let refused = AtomicU64::new(0);
    let clients = Arc::new(ClientSlots::default());
    let refused_client = AtomicU64::new(0);
    loop {
        let (tcp, peer) = tokio::select! {
            () = cancel.cancelled() => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // EMFILE and friends: back off instead of spinning; the connections that
                    // hold the descriptors finish or time out meanwhile.
                    tracing::warn!(error = %e, "accepting an HTTP connection failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let Ok(permit) = Arc::clone(&slots).try_acquire_owned() else {
            // Logged at the 1st, 2nd, 4th, 8th, ... refusal: a flood must not flood the log.
            let n = refused.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                tracing::warn!(
                    max = limits.max_connections,
                    refused = n,
                    "HTTP connection refused: server.max_http_connections are open"
                );
            }
            metrics::counter!(crate::metrics::HTTP_CONNECTIONS_REFUSED_TOTAL).increment(1);
            drop(tcp);
            continue;
        };
        let client = client_key(peer.ip());
        let Some(client_permit) = clients.try_acquire(client, limits.max_connections_per_client)
        else {
            let n = refused_client.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                tracing::warn!(
                    %client,
                    max = limits.max_connections_per_client,
                    refused = n,
                    "HTTP connection refused: server.max_http_connections_per_client are open from this client"
                );
            }
            metrics::counter!(crate::metrics::HTTP_PER_CLIENT_REFUSED).increment(1);
            drop(tcp);
            continue;
        };
        // Nagle alone pushed p99 WebSocket delivery from ~0.6 ms to ~17 ms here.
        let _ = tcp.set_nodelay(true);
        let service = app
            .clone()
            .map_request(|req: Request<Incoming>| req.map(Body::new));
        let builder = Arc::clone(&builder);
        let watcher = graceful.watcher();
        let tls = limits.tls.clone();
        let handshake_deadline = limits.header_read_timeout;
        tokio::spawn(async move {
            let io = match tls {
                None => Either::Left(tcp),
                Some(Tls(acceptor)) => {
                    match tokio::time::timeout(handshake_deadline, acceptor.accept(tcp)).await {
                        Ok(Ok(tls)) => Either::Right(tls),
                        Ok(Err(e)) => {
                            tracing::debug!(error = %e, "TLS handshake failed");
                            return;
                        }
                        Err(_) => {
                            tracing::debug!("TLS handshake timed out");
                            return;
                        }
                    }
                }
            };
            let conn = builder.serve_connection_with_upgrades(
                TokioIo::new(io),
                TowerToHyperService::new(service),
            );
            if let Err(e) = watcher.watch(conn.into_owned()).await {
                tracing::trace!(error = %e, "HTTP connection ended with an error");
            }
            drop(permit);
            drop(client_permit);
        });
    }
    drop(listener);
    if tokio::time::timeout(limits.shutdown_grace, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!("HTTP connections did not finish in time");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_keys_group_an_ipv6_host_by_its_64_and_unmap_ipv4() {
        let a: IpAddr = "2001:db8:1:2:aaaa::1".parse().unwrap();
        let b: IpAddr = "2001:db8:1:2:ffff:1:2:3".parse().unwrap();
        let c: IpAddr = "2001:db8:1:3::1".parse().unwrap();
        assert_eq!(client_key(a), client_key(b));
        assert_ne!(client_key(a), client_key(c));
        assert_eq!(client_key(a), "2001:db8:1:2::".parse::<IpAddr>().unwrap());
        let mapped: IpAddr = "::ffff:10.0.0.7".parse().unwrap();
        assert_eq!(client_key(mapped), "10.0.0.7".parse::<IpAddr>().unwrap());
        let v4: IpAddr = "10.0.0.7".parse().unwrap();
        assert_eq!(client_key(v4), v4);
    }

    #[test]
    fn a_client_gets_max_slots_and_each_one_given_back_is_usable_again() {
        let slots = Arc::new(ClientSlots::default());
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let mut held: Vec<_> = (0..3).map(|_| slots.try_acquire(a, 3).unwrap()).collect();
        assert!(slots.try_acquire(a, 3).is_none(), "a fourth for a");
        let other = slots.try_acquire(b, 3).expect("b is not limited by a");
        held.pop();
        let again = slots.try_acquire(a, 3).expect("the slot given back");
        drop((held, again, other));
        // Nothing left behind for clients that are gone.
        assert!(slots.open.lock().unwrap().is_empty());
    }
}
