//! HTTPS, where the configuration names a certificate and its key (`[tls]` in the
//! config file): a bearer token on a non-local bind must not cross the network in the
//! clear. rustls on ring (no system OpenSSL); each connection is accepted, its TLS
//! handshake made, and then served by hyper exactly as `axum::serve` serves plain ones,
//! the peer's address in the request's `ConnectInfo` for the rate limit. Behind a
//! reverse proxy that terminates TLS (nginx, Caddy) the daemon can stay on plain HTTP
//! on loopback instead.

use std::path::PathBuf;
use std::sync::Arc;

use axum::Router;
use axum::extract::ConnectInfo;
use hyper_util::rt::TokioIo;
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tower::ServiceExt;

/// The certificate chain and key, PEM files.
#[derive(Clone, Debug, PartialEq, Eq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    /// The server's certificate, then any intermediates.
    pub cert: PathBuf,
    /// Its private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("tls.cert {path}: {problem}; give the server's certificate as PEM")]
    Cert { path: PathBuf, problem: String },
    #[error("tls.key {path}: {problem}; give the certificate's private key as PEM")]
    Key { path: PathBuf, problem: String },
    #[error("the certificate and key do not make a TLS server: {0}")]
    Config(rustls::Error),
}

/// A TLS acceptor from the files: read and checked when the daemon starts, so a wrong
/// path or a key of another certificate stops it with the reason.
pub fn acceptor(files: &TlsFiles) -> Result<tokio_rustls::TlsAcceptor, TlsError> {
    let cert_error = |problem: String| TlsError::Cert {
        path: files.cert.clone(),
        problem,
    };
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(&files.cert)
        .map_err(|e| cert_error(e.to_string()))?
        .collect::<Result<_, _>>()
        .map_err(|e| cert_error(e.to_string()))?;
    if certs.is_empty() {
        return Err(cert_error("holds no certificate".into()));
    }
    let key = PrivateKeyDer::from_pem_file(&files.key).map_err(|e| TlsError::Key {
        path: files.key.clone(),
        problem: e.to_string(),
    })?;
    // ring, deprecated by rustls for want of post-quantum key exchange: aws-lc-rs has it,
    // but needs cmake and more of a C toolchain to build than this project asks for.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(TlsError::Config)?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(TlsError::Config)?;
    Ok(tokio_rustls::TlsAcceptor::from(Arc::new(config)))
}

/// Serve `app` over TLS on `listener` until `shutdown`; connections still open then
/// (the event streams) are closed.
pub async fn serve(
    listener: tokio::net::TcpListener,
    acceptor: tokio_rustls::TlsAcceptor,
    app: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let mut connections = tokio::task::JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        let (tcp, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                // A connection that failed before it was accepted (reset, out of
                // descriptors for a moment) is that client's problem, not the daemon's.
                Err(e) => {
                    tracing::warn!("accepting a connection: {e}");
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let acceptor = acceptor.clone();
        let app = app.clone();
        connections.spawn(async move {
            let tls = match acceptor.accept(tcp).await {
                Ok(tls) => tls,
                Err(e) => {
                    tracing::debug!(%peer, "TLS handshake: {e}");
                    return;
                }
            };
            let service = hyper::service::service_fn(move |mut request: hyper::Request<_>| {
                request.extensions_mut().insert(ConnectInfo(peer));
                app.clone().oneshot(request.map(axum::body::Body::new))
            });
            if let Err(e) = hyper::server::conn::http1::Builder::new()
                .serve_connection(TokioIo::new(tls), service)
                .with_upgrades()
                .await
            {
                tracing::debug!(%peer, "connection: {e}");
            }
        });
        // Reap finished connections as we go.
        while connections.try_join_next().is_some() {}
    }
    connections.shutdown().await;
    Ok(())
}
