//! Downloads over HTTPS trust what curl and pip trust: a server whose certificate is signed by a
//! CA that only `SSL_CERT_FILE` names is accepted (and refused without it), and `HTTPS_PROXY`
//! is used unless `NO_PROXY` names the host.

use std::sync::atomic::Ordering;

use graspmolmo_tests::https::{ConnectProxy, HttpsServer, Reply, Routes, TestCa};
use graspmolmo_weights::http::{HttpClient, ProxyConfig, TrustConfig};

fn server(ca: &TestCa) -> HttpsServer {
    let mut routes = Routes::new();
    routes.insert("GET /hello".into(), Reply::ok("hello over TLS"));
    routes.insert(
        "GET /moved".into(),
        Reply {
            status: 302,
            headers: vec![("Location".into(), "/hello".into())],
            body: vec![],
        },
    );
    HttpsServer::start(ca, routes)
}

fn body(client: &HttpClient, url: &str) -> Result<String, String> {
    client
        .get(url, &[])
        .map_err(|e| e.to_string())
        .and_then(|r| r.into_string().map_err(|e| e.to_string()))
}

#[test]
fn a_ca_named_by_ssl_cert_file_is_trusted_and_only_then() {
    let ca = TestCa::new();
    let dir = tempfile::tempdir().unwrap();
    let ca_file = ca.write_ca(dir.path());
    let srv = server(&ca);
    // Platform store + bundled roots + the file, as `SSL_CERT_FILE` gives it.
    let trust = TrustConfig {
        cert_file: Some(ca_file.clone()),
        ..TrustConfig::from_env()
    };
    let client = HttpClient::new(&trust, ProxyConfig::default()).unwrap();
    assert_eq!(body(&client, &srv.url("/hello")).unwrap(), "hello over TLS");
    // Redirects are followed.
    assert_eq!(body(&client, &srv.url("/moved")).unwrap(), "hello over TLS");
    // A folder of PEM files (`SSL_CERT_DIR`) works the same way.
    let by_dir = TrustConfig {
        cert_file: None,
        cert_dirs: vec![dir.path().to_path_buf()],
        platform: false,
        bundled: true,
    };
    let client = HttpClient::new(&by_dir, ProxyConfig::default()).unwrap();
    assert_eq!(body(&client, &srv.url("/hello")).unwrap(), "hello over TLS");
    // Without the CA: refused, with the cause and what to do.
    let bundled_only = TrustConfig {
        platform: true,
        bundled: true,
        ..Default::default()
    };
    let client = HttpClient::new(&bundled_only, ProxyConfig::default()).unwrap();
    let err = body(&client, &srv.url("/hello")).unwrap_err();
    assert!(err.contains("UnknownIssuer"), "{err}");
    assert!(err.contains("SSL_CERT_FILE"), "{err}");
    assert!(err.contains(&srv.url("/hello")), "{err}");
    // A 404 names the URL and the status.
    let client =
        HttpClient::new(&TrustConfig::only_file(&ca_file), ProxyConfig::default()).unwrap();
    let err = body(&client, &srv.url("/missing")).unwrap_err();
    assert!(
        err.contains("HTTP 404") && err.contains("/missing"),
        "{err}"
    );
}

#[test]
fn https_proxy_is_used_unless_no_proxy_names_the_host() {
    let ca = TestCa::new();
    let dir = tempfile::tempdir().unwrap();
    let trust = TrustConfig::only_file(&ca.write_ca(dir.path()));
    let srv = server(&ca);
    let proxy = ConnectProxy::start();
    let via = |no_proxy: &[&str]| ProxyConfig {
        https: Some((proxy.url(), "HTTPS_PROXY")),
        http: None,
        no_proxy: no_proxy.iter().map(|s| s.to_string()).collect(),
    };
    let client = HttpClient::new(&trust, via(&[])).unwrap();
    assert_eq!(body(&client, &srv.url("/hello")).unwrap(), "hello over TLS");
    assert_eq!(proxy.tunnels.load(Ordering::SeqCst), 1);
    for bypass in [&["127.0.0.1"][..], &["localhost", "127.0.0.1"], &["*"]] {
        let client = HttpClient::new(&trust, via(bypass)).unwrap();
        assert_eq!(body(&client, &srv.url("/hello")).unwrap(), "hello over TLS");
    }
    assert_eq!(
        proxy.tunnels.load(Ordering::SeqCst),
        1,
        "NO_PROXY was ignored"
    );
    // NO_PROXY for another port of the host does not bypass.
    let client = HttpClient::new(&trust, via(&["127.0.0.1:1"])).unwrap();
    body(&client, &srv.url("/hello")).unwrap();
    assert_eq!(proxy.tunnels.load(Ordering::SeqCst), 2);
}
