//! TLS, mutual TLS and the bearer token on a real `vln.v1.Rollout` server over loopback,
//! with certificates minted here (rcgen): a good actor registers; a missing or wrong token
//! is UNAUTHENTICATED; a certificate from another CA, an expired one, or none under mutual
//! TLS is refused in the handshake; each refusal is counted, health needs no token, and the
//! server keeps serving the good actor. Bad files and an open listen address are start-up
//! errors that name the flag and the file.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
    KeyUsagePurpose,
};
use serving::security::{
    ClientSecurity, ClientSecurityArgs, HealthArgs, Rejections, ServerSecurity, ServerSecurityArgs,
};
use transport::grpc::GrpcLink;
use transport::{ActorLink, Hello, Intake, LinkError, RunInfo};

fn ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name.push(DnType::CommonName, name);
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    CertifiedIssuer::self_signed(p, KeyPair::generate().unwrap()).unwrap()
}

/// Writes `name.pem` and `name.key`: a certificate for `localhost` signed by `ca`, for a
/// server or a client, valid now or expired in 2021.
fn leaf(
    dir: &Path,
    name: &str,
    ca: &CertifiedIssuer<'static, KeyPair>,
    client: bool,
    expired: bool,
) -> (PathBuf, PathBuf) {
    let mut p = CertificateParams::new(vec!["localhost".to_owned()]).unwrap();
    p.distinguished_name.push(DnType::CommonName, name);
    p.extended_key_usages = vec![if client {
        ExtendedKeyUsagePurpose::ClientAuth
    } else {
        ExtendedKeyUsagePurpose::ServerAuth
    }];
    if expired {
        p.not_before = rcgen::date_time_ymd(2020, 1, 1);
        p.not_after = rcgen::date_time_ymd(2021, 1, 1);
    }
    let key = KeyPair::generate().unwrap();
    let cert = p.signed_by(&key, ca).unwrap();
    let (c, k) = (dir.join(format!("{name}.pem")), dir.join(format!("{name}.key")));
    std::fs::write(&c, cert.pem()).unwrap();
    std::fs::write(&k, key.serialize_pem()).unwrap();
    (c, k)
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn info() -> RunInfo {
    RunInfo {
        run: "run-tls".into(),
        dataset_hash: "d1".into(),
        feature_hash: "f1".into(),
        config_json: "{}".into(),
    }
}

fn hello() -> Hello {
    Hello {
        name: "test".into(),
        threads: 1,
        capabilities: vec!["il".into()],
        dataset_hash: "d1".into(),
        feature_hash: "f1".into(),
    }
}

/// Everything a test needs: one CA for the deployment, another one, and their files.
struct Pki {
    dir: tempfile::TempDir,
    ca: PathBuf,
    other_ca: PathBuf,
    server: (PathBuf, PathBuf),
    expired_server: (PathBuf, PathBuf),
    client: (PathBuf, PathBuf),
    expired_client: (PathBuf, PathBuf),
    other_client: (PathBuf, PathBuf),
    token: PathBuf,
    wrong_token: PathBuf,
}

fn pki() -> Pki {
    let dir = tempfile::tempdir().unwrap();
    let (good, other) = (ca("envdrop test CA"), ca("another CA"));
    let d = dir.path().to_owned();
    Pki {
        ca: write(&d, "ca.pem", &good.pem()),
        other_ca: write(&d, "other-ca.pem", &other.pem()),
        server: leaf(&d, "server", &good, false, false),
        expired_server: leaf(&d, "expired-server", &good, false, true),
        client: leaf(&d, "client", &good, true, false),
        expired_client: leaf(&d, "expired-client", &good, true, true),
        other_client: leaf(&d, "other-client", &other, true, false),
        token: write(&d, "token", "s3cret-token\n"),
        wrong_token: write(&d, "wrong-token", "not-the-token"),
        dir,
    }
}

/// A Rollout server with TLS (`server` certificate), mutual TLS (clients of `ca`) and the token.
fn server(p: &Pki, server: &(PathBuf, PathBuf)) -> (transport::grpc::Server, Arc<Rejections>) {
    let args = ServerSecurityArgs {
        tls_cert: Some(server.0.clone()),
        tls_key: Some(server.1.clone()),
        tls_client_ca: Some(p.ca.clone()),
        auth_token_file: Some(p.token.clone()),
        insecure: false,
    };
    let security = ServerSecurity::load(&args, "127.0.0.1:0".parse().unwrap(), "test").unwrap();
    let rejections = Arc::clone(&security.rejections);
    let intake = Arc::new(Intake::new(info(), Duration::from_secs(30)));
    let s = transport::grpc::serve(intake, "127.0.0.1:0".parse().unwrap(), &security).unwrap();
    (s, rejections)
}

fn client_args(ca: &Path, cert: Option<&(PathBuf, PathBuf)>, token: Option<&Path>) -> ClientSecurityArgs {
    ClientSecurityArgs {
        tls_ca: Some(ca.to_owned()),
        tls_domain: Some("localhost".into()),
        tls_cert: cert.map(|c| c.0.clone()),
        tls_key: cert.map(|c| c.1.clone()),
        auth_token_file: token.map(Path::to_owned),
    }
}

fn register(addr: std::net::SocketAddr, args: &ClientSecurityArgs) -> Result<(), LinkError> {
    let security = ClientSecurity::load(args).unwrap();
    let mut link = GrpcLink::new(&format!("grpcs://{addr}"), &security).unwrap();
    link.register(&hello()).map(|_| ())
}

/// Waits (with a deadline) until `count` reaches `want`: the server counts a refused
/// handshake on its own task, maybe after the client has seen its error.
fn wait_count(count: impl Fn() -> u64, want: u64, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while count() < want {
        assert!(Instant::now() < deadline, "{what}: counted {} of {want}", count());
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(count(), want, "{what}: counted once");
}

#[test]
fn tokens_and_certificates_are_checked_and_every_refusal_is_counted() {
    let p = pki();
    let (s, refused) = server(&p, &p.server);
    let good = client_args(&p.ca, Some(&p.client), Some(&p.token));
    register(s.addr, &good).expect("a client with the CA, its certificate and the token registers");

    // Health needs no token (probes hold no secret), but still the TLS of the deployment.
    let health = HealthArgs {
        endpoint: format!("grpcs://{}", s.addr),
        service: String::new(),
        timeout: 5.0,
        security: client_args(&p.ca, Some(&p.client), None),
    };
    serving::security::probe(&health).expect("health over TLS without a token");

    for (token, why) in [
        (None, "no `authorization"),
        (Some(p.wrong_token.as_path()), "not this service's"),
    ] {
        let before = refused.tokens();
        match register(s.addr, &client_args(&p.ca, Some(&p.client), token)) {
            Err(LinkError::Unavailable(m)) => {
                assert!(m.starts_with("Unauthenticated") && m.contains(why), "{m}")
            }
            other => panic!("token {token:?}: expected UNAUTHENTICATED, got {other:?}"),
        }
        assert_eq!(refused.tokens(), before + 1, "each refused request is counted");
    }

    let cases: [(&str, ClientSecurityArgs); 3] = [
        (
            "no client certificate under mutual TLS",
            client_args(&p.ca, None, Some(&p.token)),
        ),
        (
            "a client certificate from another CA",
            client_args(&p.ca, Some(&p.other_client), Some(&p.token)),
        ),
        (
            "an expired client certificate",
            client_args(&p.ca, Some(&p.expired_client), Some(&p.token)),
        ),
    ];
    for (k, (what, args)) in cases.iter().enumerate() {
        assert!(register(s.addr, args).is_err(), "{what}: refused");
        wait_count(|| refused.handshakes(), k as u64 + 1, what);
    }
    // The client's side: a server whose certificate its CA did not sign.
    assert!(
        register(s.addr, &client_args(&p.other_ca, Some(&p.client), Some(&p.token))).is_err(),
        "a client that trusts another CA refuses the server"
    );
    assert_eq!(refused.tokens(), 2, "no handshake failure counted as a token");
    register(s.addr, &good).expect("the server still serves the good client");
    drop(p.dir);
}

#[test]
fn an_expired_server_certificate_is_refused_by_the_client() {
    let p = pki();
    let (s, refused) = server(&p, &p.expired_server);
    match register(s.addr, &client_args(&p.ca, Some(&p.client), Some(&p.token))) {
        Err(LinkError::Unavailable(m)) => assert!(!m.is_empty()),
        other => panic!("expected the client to refuse an expired certificate, got {other:?}"),
    }
    wait_count(|| refused.handshakes(), 1, "the aborted handshake");
}

#[test]
fn bad_files_and_open_addresses_are_start_up_errors() {
    let p = pki();
    let loopback = "127.0.0.1:0".parse().unwrap();
    let err = |args: &ServerSecurityArgs, listen| {
        format!("{:#}", ServerSecurity::load(args, listen, "test").unwrap_err())
    };
    let empty = write(p.dir.path(), "empty", " \n");
    let m = err(
        &ServerSecurityArgs {
            auth_token_file: Some(empty.clone()),
            ..Default::default()
        },
        loopback,
    );
    assert!(
        m.contains("--auth-token-file") && m.contains(&empty.display().to_string()) && m.contains("empty"),
        "{m}"
    );
    let missing = p.dir.path().join("no-such-token");
    let m = err(
        &ServerSecurityArgs {
            auth_token_file: Some(missing.clone()),
            ..Default::default()
        },
        loopback,
    );
    assert!(
        m.contains(&missing.display().to_string()) && m.contains("cannot read"),
        "{m}"
    );
    let m = err(
        &ServerSecurityArgs {
            tls_cert: Some(p.token.clone()),
            tls_key: Some(p.server.1.clone()),
            ..Default::default()
        },
        loopback,
    );
    assert!(m.contains("--tls-cert") && m.contains("token"), "not PEM: {m}");

    // Beyond loopback: TLS and a token, or --insecure.
    let open = "0.0.0.0:0".parse().unwrap();
    let m = err(&ServerSecurityArgs::default(), open);
    assert!(
        m.contains("--insecure") && m.contains("TLS") && m.contains("token"),
        "{m}"
    );
    let token_only = ServerSecurityArgs {
        auth_token_file: Some(p.token.clone()),
        ..Default::default()
    };
    assert!(err(&token_only, open).contains("TLS (--tls-cert, --tls-key)"));
    let insecure = ServerSecurityArgs {
        insecure: true,
        ..Default::default()
    };
    assert!(ServerSecurity::load(&insecure, open, "test").is_ok());
    let full = ServerSecurityArgs {
        tls_cert: Some(p.server.0.clone()),
        tls_key: Some(p.server.1.clone()),
        auth_token_file: Some(p.token.clone()),
        ..Default::default()
    };
    assert!(ServerSecurity::load(&full, open, "test").unwrap().is_tls());

    // Clients: TLS endpoints need the CA; a CA with a plain endpoint is a mistake.
    let plain = ClientSecurity::none();
    let m = format!("{:#}", plain.endpoint("grpcs://learner:50051").unwrap_err());
    assert!(m.contains("--tls-ca"), "{m}");
    let with_ca = ClientSecurity::load(&client_args(&p.ca, None, None)).unwrap();
    let m = format!("{:#}", with_ca.endpoint("grpc://learner:50051").unwrap_err());
    assert!(m.contains("plain"), "{m}");
    assert!(plain.endpoint("learner:50051").is_err(), "a URL without a scheme");
}
