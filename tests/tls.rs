//! TLS and mTLS (`server.tls.*`): certificates made here with rcgen; a
//! client with the CA and its own certificate is served, a client without
//! a certificate (under mTLS) or without TLS is refused.

mod support;

use std::time::{Duration, Instant};

use air2::proto::air2::v1 as api;
use air2::proto::air2::v1::prediction_service_client::PredictionServiceClient;
use air2::service::ModelSources;
use air2::service::config::TlsConfig;
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair, KeyUsagePurpose};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

struct Pki {
    ca: String,
    server: (String, String),
    client: (String, String),
}

fn pki() -> Pki {
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::DigitalSignature];
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let leaf = |name: &str| {
        let key = KeyPair::generate().unwrap();
        let cert = CertificateParams::new(vec![name.to_string()]).unwrap().signed_by(&key, &ca).unwrap();
        (cert.pem(), key.serialize_pem())
    };
    Pki { ca: ca.pem(), server: leaf("localhost"), client: leaf("planner") }
}

async fn channel(port: u16, tls: Option<ClientTlsConfig>) -> Result<Channel, tonic::transport::Error> {
    let scheme = if tls.is_some() { "https" } else { "http" };
    let mut e = Channel::from_shared(format!("{scheme}://127.0.0.1:{port}")).unwrap().timeout(Duration::from_secs(5));
    if let Some(t) = tls {
        e = e.tls_config(t)?;
    }
    e.connect().await
}

async fn info(port: u16, tls: Option<ClientTlsConfig>) -> Result<api::GetModelInfoResponse, String> {
    let ch = channel(port, tls).await.map_err(|e| e.to_string())?;
    PredictionServiceClient::new(ch)
        .get_model_info(api::GetModelInfoRequest {})
        .await
        .map(|r| r.into_inner())
        .map_err(|s| s.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mtls_serves_certified_clients_only() {
    let p = pki();
    let dir = tempfile::tempdir().unwrap();
    let w = |name: &str, body: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, body).unwrap();
        path
    };
    let mut cfg = support::config();
    cfg.server.tls = Some(TlsConfig {
        cert: w("server.pem", &p.server.0),
        key: w("server.key", &p.server.1),
        client_ca: Some(w("ca.pem", &p.ca)),
    });
    let sources = ModelSources::from_config(&cfg).unwrap();
    let server = support::spawn(cfg, sources).await;
    let port = server.addr.port();
    let base = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&p.ca)).domain_name("localhost");
    let certified = base.clone().identity(Identity::from_pem(&p.client.0, &p.client.1));

    let t = Instant::now();
    let r = loop {
        match info(port, Some(certified.clone())).await {
            Ok(r) => break r,
            Err(e) if e.contains("UNAVAILABLE") || e.contains("Unavailable") || e.contains("loading") => {
                assert!(t.elapsed() < Duration::from_secs(120), "never ready: {e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!("a certified client is refused: {e}"),
        }
    };
    assert_eq!(r.models.len(), 2);
    assert!(info(port, Some(base)).await.is_err(), "a client without a certificate is refused under mTLS");
    assert!(info(port, None).await.is_err(), "plaintext is refused");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unreadable_certificate_is_a_start_up_error_naming_the_key() {
    let mut cfg = support::config();
    cfg.server.tls =
        Some(TlsConfig { cert: "/nonexistent/cert.pem".into(), key: "/nonexistent/key.pem".into(), client_ca: None });
    let sources = ModelSources::from_config(&cfg).unwrap();
    let server = support::spawn(cfg, sources).await;
    let e = server.task.await.unwrap().unwrap_err().to_string();
    assert!(e.contains("server.tls.cert") && e.contains("/nonexistent/cert.pem"), "{e}");
}
