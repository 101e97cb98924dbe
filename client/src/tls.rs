//! TLS for `https://` and `wss://`: one rustls client configuration (the ring provider, the
//! system's trusted roots plus any extra CA certificates the caller gives) shared by the
//! REST client and the WebSocket stream, so that both trust exactly the same certificates.
//! Also the mapping of a failed handshake to [`Error::Tls`].

use std::sync::Arc;

use rustls::RootCertStore;
use rustls_pki_types::CertificateDer;
use rustls_pki_types::pem::PemObject;

use crate::Error;

/// The client configuration: the system's roots (when `system_roots`) and every certificate
/// of each PEM document in `extra_ca_pem`.
///
/// # Errors
///
/// [`Error::Tls`] if a PEM document holds no certificate or a certificate rustls refuses as a
/// trust anchor.
pub(crate) fn client_config(
    extra_ca_pem: &[Vec<u8>],
    system_roots: bool,
) -> Result<Arc<rustls::ClientConfig>, Error> {
    let mut roots = RootCertStore::empty();
    if system_roots {
        // Unreadable system certificates are skipped: the extra CAs may be all that is needed.
        let native = rustls_native_certs::load_native_certs();
        roots.add_parsable_certificates(native.certs);
    }
    for (i, pem) in extra_ca_pem.iter().enumerate() {
        let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(pem)
            .collect::<Result<_, _>>()
            .map_err(|e| Error::Tls(format!("CA certificate {}: not PEM: {e}", i + 1)))?;
        if certs.is_empty() {
            return Err(Error::Tls(format!(
                "CA certificate {}: no `BEGIN CERTIFICATE` block in the PEM",
                i + 1
            )));
        }
        for c in certs {
            roots
                .add(c)
                .map_err(|e| Error::Tls(format!("CA certificate {}: {e}", i + 1)))?;
        }
    }
    // ring rather than aws-lc-rs: it builds with just a C compiler (aws-lc-rs wants cmake and
    // takes minutes on two cores). rustls 0.23.48 deprecates this constructor because ring
    // has no post-quantum key exchange; classical X25519/ECDHE is what the server offers today.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| Error::Tls(e.to_string()))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// The rustls error somewhere in `e`'s chain of sources, if any. An `io::Error` hides the
/// error it wraps from `source()` (it returns the inner error's source), so it is unwrapped
/// with `get_ref` too.
pub(crate) fn find_rustls_error<'a>(
    e: &'a (dyn std::error::Error + 'static),
) -> Option<&'a rustls::Error> {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if let Some(r) = err.downcast_ref::<rustls::Error>() {
            return Some(r);
        }
        if let Some(io) = err.downcast_ref::<std::io::Error>()
            && let Some(inner) = io.get_ref()
            && let Some(r) = find_rustls_error(inner)
        {
            return Some(r);
        }
        cur = err.source();
    }
    None
}

/// A failed TLS handshake as an [`Error::Tls`] naming the server and what went wrong, with a
/// hint for an untrusted certificate.
pub(crate) fn handshake_error(server: &str, e: &rustls::Error) -> Error {
    let hint = match e {
        rustls::Error::InvalidCertificate(rustls::CertificateError::UnknownIssuer) => {
            " (the server's certificate is not signed by a trusted CA: add that CA with \
             ClientBuilder::ca_cert_pem)"
        }
        rustls::Error::InvalidCertificate(_) => " (the server's certificate was refused)",
        rustls::Error::InvalidMessage(_) => " (is the server speaking TLS on this port?)",
        _ => "",
    };
    Error::Tls(format!("{server}: {e}{hint}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pem_without_a_certificate_is_refused() {
        let e = client_config(&[b"hello".to_vec()], false).unwrap_err();
        assert!(
            matches!(&e, Error::Tls(m) if m.contains("no `BEGIN CERTIFICATE`")),
            "{e}"
        );
        assert!(client_config(&[], false).is_ok());
    }

    #[test]
    fn a_rustls_error_is_found_inside_an_io_error() {
        let inner = rustls::Error::InvalidCertificate(rustls::CertificateError::UnknownIssuer);
        let io = std::io::Error::new(std::io::ErrorKind::InvalidData, inner.clone());
        assert_eq!(find_rustls_error(&io), Some(&inner));
        let other = std::io::Error::other("no");
        assert_eq!(find_rustls_error(&other), None);
        let m = handshake_error("https://h:1", &inner).to_string();
        assert!(m.contains("ca_cert_pem"), "{m}");
    }
}
