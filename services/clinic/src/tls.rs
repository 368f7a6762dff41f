//! HTTPS for the clinic service (`tls_cert_file` and `tls_key_file` in its config): the rustls
//! server settings. Each connection's handshake runs in its own task under the header-read
//! timeout ([`crate::http`]): a client that connects and says nothing holds only its own
//! connection, for that long.

use std::path::Path;
use std::sync::Arc;

use anyhow::{anyhow, Context};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::TlsAcceptor;

/// The server's TLS settings from PEM files: the certificate chain and its private key.
pub fn acceptor(cert: &Path, key: &Path) -> anyhow::Result<TlsAcceptor> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .with_context(|| format!("tls_cert_file {}", cert.display()))?
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow!("tls_cert_file {}: {e}", cert.display()))?;
    if certs.is_empty() {
        anyhow::bail!("tls_cert_file {}: no certificate in it", cert.display());
    }
    let key = PrivateKeyDer::from_pem_file(key)
        .map_err(|e| anyhow!("tls_key_file {}: {e}", key.display()))?;
    // ring: the provider Zenoh's TLS already builds (aws-lc-rs, with the post-quantum key
    // exchange, would add a C build of its own to every machine).
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| anyhow!("TLS versions: {e}"))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| anyhow!("the certificate and key do not make a TLS server: {e}"))?;
    Ok(TlsAcceptor::from(Arc::new(config)))
}
