//! HTTPS: with `[tls]` in its configuration the daemon speaks only TLS, with the named
//! certificate (a self-signed one made here); a client that trusts it gets the API, one
//! that does not is refused in the handshake, plain HTTP gets no answer, and a wrong
//! certificate or key stops the daemon before it listens, saying which file.

use std::path::Path;
use std::sync::Arc;

use reflectd::daemon::tls::TlsFiles;
use reflectd::daemon::{Config, Daemon};
use rustls_pki_types::{CertificateDer, ServerName};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// A self-signed certificate for localhost and 127.0.0.1, written as PEM files in `dir`.
fn certificate(dir: &Path, name: &str) -> (TlsFiles, CertificateDer<'static>) {
    let made =
        rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let files = TlsFiles {
        cert: dir.join(format!("{name}.pem")),
        key: dir.join(format!("{name}.key")),
    };
    std::fs::write(&files.cert, made.cert.pem()).unwrap();
    std::fs::write(&files.key, made.key_pair.serialize_pem()).unwrap();
    (files, made.cert.der().clone())
}

fn config(data: &Path, tls: Option<TlsFiles>) -> Config {
    Config {
        tls,
        ..Config::local(
            "127.0.0.1:0".parse().unwrap(),
            crate::common::small_profile(32),
            data.to_owned(),
        )
    }
}

/// A TLS client trusting `roots`.
fn client(roots: &[CertificateDer<'static>]) -> tokio_rustls::TlsConnector {
    let mut store = rustls::RootCertStore::empty();
    for r in roots {
        store.add(r.clone()).unwrap();
    }
    #[allow(deprecated)] // ring, as the daemon uses
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(store)
        .with_no_client_auth();
    tokio_rustls::TlsConnector::from(Arc::new(config))
}

const REQUEST: &[u8] = b"GET /api/v1/rig HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_certificate_the_daemon_speaks_only_tls() {
    let dir = tempfile::tempdir().unwrap();
    let (files, der) = certificate(dir.path(), "server");
    let daemon = Daemon::bind(config(&dir.path().join("data"), Some(files)))
        .await
        .unwrap();
    assert!(daemon.is_tls());
    let addr = daemon.addr;
    tokio::spawn(daemon.serve(std::future::pending()));

    // A client that trusts the certificate gets the API over TLS.
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut tls = client(std::slice::from_ref(&der))
        .connect(ServerName::try_from("localhost").unwrap(), tcp)
        .await
        .unwrap();
    tls.write_all(REQUEST).await.unwrap();
    let mut answer = String::new();
    tls.read_to_string(&mut answer).await.unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    assert!(answer.contains("\"lights\""), "{answer}");

    // One that does not trust it is refused in the handshake.
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let other = certificate(dir.path(), "other").1;
    let refused = client(&[other])
        .connect(ServerName::try_from("localhost").unwrap(), tcp)
        .await;
    assert!(
        refused.is_err(),
        "a client that does not trust the certificate connected"
    );

    // Plain HTTP gets no HTTP answer: the bytes are not a TLS hello.
    let mut plain = tokio::net::TcpStream::connect(addr).await.unwrap();
    plain.write_all(REQUEST).await.unwrap();
    let mut bytes = Vec::new();
    let _ = tokio::time::timeout(
        std::time::Duration::from_secs(5),
        plain.read_to_end(&mut bytes),
    )
    .await
    .expect("the daemon closes a plain connection");
    assert!(
        !bytes.starts_with(b"HTTP/"),
        "{:?}",
        String::from_utf8_lossy(&bytes)
    );
}

#[tokio::test]
async fn a_wrong_certificate_or_key_stops_the_daemon_saying_which() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (good, _) = certificate(dir.path(), "good");
    let (other, _) = certificate(dir.path(), "other");
    let missing = TlsFiles {
        cert: dir.path().join("absent.pem"),
        key: good.key.clone(),
    };
    let message = |files: TlsFiles| {
        let data = data.clone();
        async move {
            Daemon::bind(config(&data, Some(files)))
                .await
                .err()
                .expect("the daemon started")
                .to_string()
        }
    };
    let m = message(missing).await;
    assert!(m.contains("tls.cert") && m.contains("absent.pem"), "{m}");
    let m = message(TlsFiles {
        cert: good.cert.clone(),
        key: good.cert.clone(),
    })
    .await;
    assert!(m.contains("tls.key"), "{m}");
    // The key of another certificate.
    let m = message(TlsFiles {
        cert: good.cert.clone(),
        key: other.key.clone(),
    })
    .await;
    assert!(m.contains("do not make a TLS server"), "{m}");
}
