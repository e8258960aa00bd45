//! Who may talk to a service that other hosts reach: TLS (and mutual TLS) from PEM files,
//! a bearer token read from a file, and the rule that a service listening beyond
//! loopback has both unless `--insecure` is given. Every cross-host gRPC service (the
//! learner's `vln.v1.Rollout`, `vln.v1.Speaker`, `vln.v1.Navigator`) serves through
//! [`ServerSecurity`]; every client (actors, the evaluator's clients, `health`) connects
//! through [`ClientSecurity`].
//!
//! TLS is rustls with the `ring` provider (no aws-lc C build). The server runs the
//! handshakes itself, so a refused one (unknown CA, expired certificate, no client
//! certificate under mutual TLS) is logged and counted in [`Rejections`] like a bad
//! token is. The token is compared in constant time; `grpc.health.v1.Health` needs none,
//! so probes work without the secret. The token is never taken from argv or the
//! environment: only `--auth-token-file`.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context as TaskContext, Poll};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use subtle::ConstantTimeEq;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tonic::Status;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

/// How long a client has to finish its TLS handshake.
const HANDSHAKE: Duration = Duration::from_secs(10);
/// Requests on this path prefix need no token (liveness and readiness probes).
const HEALTH: &str = "/grpc.health.v1.Health/";

/// A server's flags: TLS, mutual TLS, the token, and `--insecure`.
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct ServerSecurityArgs {
    /// TLS: the PEM certificate chain this server presents (with --tls-key).
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS: the PEM private key of --tls-cert.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: callers must present a certificate signed by this PEM CA.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Callers must send `authorization: Bearer TOKEN`, TOKEN being this file's content
    /// (surrounding whitespace ignored). Health checks need no token.
    #[arg(long, value_name = "FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// Listen beyond loopback without TLS and a token (anyone who reaches the port may
    /// call the service): only on a network you trust.
    #[arg(long)]
    pub insecure: bool,
}

/// A client's flags: the CA that signs the servers' certificates, the name they carry,
/// this client's own certificate under mutual TLS, and the token.
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct ClientSecurityArgs {
    /// TLS (grpcs:// or https:// endpoints): the PEM CA that signed the server's certificate.
    #[arg(long, value_name = "PEM")]
    pub tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry [default: the endpoint's host].
    #[arg(long, value_name = "NAME")]
    pub tls_domain: Option<String>,
    /// Mutual TLS: the PEM certificate chain this client presents (with --tls-key).
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// Mutual TLS: the PEM private key of --tls-cert.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Send `authorization: Bearer TOKEN`, TOKEN being this file's content.
    #[arg(long, value_name = "FILE")]
    pub auth_token_file: Option<PathBuf>,
}

/// What a server refused: failed TLS handshakes and requests without the token.
#[derive(Debug, Default)]
pub struct Rejections {
    pub handshakes: AtomicU64,
    pub tokens: AtomicU64,
}

impl Rejections {
    pub fn handshakes(&self) -> u64 {
        self.handshakes.load(Ordering::Relaxed)
    }

    pub fn tokens(&self) -> u64 {
        self.tokens.load(Ordering::Relaxed)
    }
}

/// Reads a token file: its content without surrounding whitespace, which must be
/// non-empty visible ASCII (it travels in a header).
pub fn read_token(path: &Path) -> Result<String> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--auth-token-file {}: cannot read it", path.display()))?;
    let token = text.trim();
    if token.is_empty() {
        bail!("--auth-token-file {}: the file is empty", path.display());
    }
    if let Some(c) = token.chars().find(|c| !c.is_ascii_graphic()) {
        bail!(
            "--auth-token-file {}: the token holds {c:?}; use visible ASCII without spaces",
            path.display()
        );
    }
    Ok(token.to_owned())
}

fn read_certs(path: &Path, flag: &str) -> Result<Vec<CertificateDer<'static>>> {
    let certs = CertificateDer::pem_file_iter(path)
        .with_context(|| format!("{flag} {}: cannot read it", path.display()))?
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{flag} {}: not PEM certificates", path.display()))?;
    if certs.is_empty() {
        bail!("{flag} {}: no certificate in the file", path.display());
    }
    Ok(certs)
}

fn read_key(path: &Path, flag: &str) -> Result<PrivateKeyDer<'static>> {
    PrivateKeyDer::from_pem_file(path)
        .with_context(|| format!("{flag} {}: no PEM private key", path.display()))
}

/// rustls' ring provider. rustls 0.23.48 deprecated it for lacking post-quantum key
/// exchange (which only its aws-lc provider has); ring is kept on purpose, so that no
/// C/assembly build of aws-lc enters the project.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn server_tls(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<Arc<rustls::ServerConfig>> {
    let chain = read_certs(cert, "--tls-cert")?;
    let key = read_key(key, "--tls-key")?;
    let builder = rustls::ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?;
    let builder = match client_ca {
        Some(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            for c in read_certs(ca, "--tls-client-ca")? {
                roots
                    .add(c)
                    .with_context(|| format!("--tls-client-ca {}", ca.display()))?;
            }
            let verifier =
                rustls::server::WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider())
                    .build()
                    .with_context(|| format!("--tls-client-ca {}", ca.display()))?;
            builder.with_client_cert_verifier(verifier)
        }
        None => builder.with_no_client_auth(),
    };
    let mut config = builder
        .with_single_cert(chain, key)
        .with_context(|| format!("--tls-cert {} with --tls-key", cert.display()))?;
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(Arc::new(config))
}

/// A server's TLS and token, and what it refused.
#[derive(Clone)]
pub struct ServerSecurity {
    tls: Option<TlsAcceptor>,
    expected: Option<Arc<[u8]>>,
    pub rejections: Arc<Rejections>,
}

impl std::fmt::Debug for ServerSecurity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerSecurity")
            .field("tls", &self.tls.is_some())
            .field("token", &self.expected.is_some())
            .finish()
    }
}

impl Default for ServerSecurity {
    fn default() -> ServerSecurity {
        ServerSecurity::none()
    }
}

impl ServerSecurity {
    /// No TLS, no token (loopback services started by a learner, tests).
    pub fn none() -> ServerSecurity {
        ServerSecurity {
            tls: None,
            expected: None,
            rejections: Arc::default(),
        }
    }

    /// Reads the files `args` names, and refuses a `listen` address beyond loopback
    /// without both TLS and a token unless `--insecure` (then it warns). `what` names the
    /// service in messages.
    pub fn load(args: &ServerSecurityArgs, listen: SocketAddr, what: &str) -> Result<ServerSecurity> {
        let tls = match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => Some(TlsAcceptor::from(server_tls(
                cert,
                key,
                args.tls_client_ca.as_deref(),
            )?)),
            (None, None) if args.tls_client_ca.is_some() => {
                bail!("--tls-client-ca needs --tls-cert and --tls-key")
            }
            (None, None) => None,
            _ => bail!("--tls-cert and --tls-key go together"),
        };
        let expected = match &args.auth_token_file {
            Some(path) => Some(Arc::from(format!("Bearer {}", read_token(path)?).into_bytes())),
            None => None,
        };
        if !listen.ip().is_loopback() && (tls.is_none() || expected.is_none()) {
            let missing = match (tls.is_none(), expected.is_none()) {
                (true, true) => "TLS (--tls-cert, --tls-key) and a token (--auth-token-file)",
                (true, false) => "TLS (--tls-cert, --tls-key)",
                _ => "a token (--auth-token-file)",
            };
            if !args.insecure {
                bail!(
                    "{what}: --listen {listen} reaches beyond this host without {missing}; give them, or \
                     --insecure on a network you trust"
                );
            }
            tracing::warn!(
                "{what} listens on {listen} without {missing} (--insecure): anyone who reaches it may call it"
            );
        }
        Ok(ServerSecurity {
            tls,
            expected,
            rejections: Arc::default(),
        })
    }

    pub fn is_tls(&self) -> bool {
        self.tls.is_some()
    }

    /// The tower layer that checks the token of every request but health checks.
    pub fn layer(&self) -> AuthLayer {
        AuthLayer {
            expected: self.expected.clone(),
            rejections: Arc::clone(&self.rejections),
        }
    }

    /// `listener`'s connections (`TCP_NODELAY` set), through the TLS handshake when TLS
    /// is on. Must be called inside a tokio runtime.
    pub fn incoming(&self, listener: tokio::net::TcpListener) -> Incoming {
        match &self.tls {
            None => Box::pin(tokio_stream::StreamExt::map(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                |stream| {
                    let stream = stream?;
                    stream.set_nodelay(true)?;
                    Ok(Conn::Plain(stream))
                },
            )),
            Some(acceptor) => tls_incoming(listener, acceptor.clone(), Arc::clone(&self.rejections)),
        }
    }
}

/// Accepted connections, each a [`Conn`].
pub type Incoming = Pin<Box<dyn tokio_stream::Stream<Item = io::Result<Conn>> + Send>>;

fn tls_incoming(
    listener: tokio::net::TcpListener,
    acceptor: TlsAcceptor,
    rejections: Arc<Rejections>,
) -> Incoming {
    let (tx, rx) = tokio::sync::mpsc::channel::<io::Result<Conn>>(16);
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = tokio::select! {
                accepted = listener.accept() => match accepted {
                    Ok(a) => a,
                    Err(e) => {
                        tracing::warn!("accepting a connection: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                },
                _ = tx.closed() => return,
            };
            let _ = tcp.set_nodelay(true);
            let (tx, acceptor, rejections) = (tx.clone(), acceptor.clone(), Arc::clone(&rejections));
            // Each handshake on its own task: a slow or silent client delays no one else.
            tokio::spawn(async move {
                match tokio::time::timeout(HANDSHAKE, acceptor.accept(tcp)).await {
                    Ok(Ok(tls)) => {
                        let _ = tx.send(Ok(Conn::Tls(Box::new(tls)))).await;
                    }
                    Ok(Err(e)) => {
                        rejections.handshakes.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%peer, "TLS handshake refused: {e}");
                    }
                    Err(_) => {
                        rejections.handshakes.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%peer, "TLS handshake not finished within {HANDSHAKE:?}");
                    }
                }
            });
        }
    });
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

/// One accepted connection: plain TCP or TLS over it.
#[derive(Debug)]
pub enum Conn {
    Plain(TcpStream),
    Tls(Box<tokio_rustls::server::TlsStream<TcpStream>>),
}

impl Connected for Conn {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        match self {
            Conn::Plain(s) => s.connect_info(),
            Conn::Tls(s) => s.get_ref().0.connect_info(),
        }
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut TaskContext<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(self: Pin<&mut Self>, cx: &mut TaskContext<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_write(cx, buf),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut TaskContext<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_write_vectored(cx, bufs),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Conn::Plain(s) => s.is_write_vectored(),
            Conn::Tls(s) => s.is_write_vectored(),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut TaskContext<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_flush(cx),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut TaskContext<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }
}

/// Checks `authorization: Bearer TOKEN` on every request but health checks.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    expected: Option<Arc<[u8]>>,
    rejections: Arc<Rejections>,
}

impl<S> tower_layer::Layer<S> for AuthLayer {
    type Service = Auth<S>;

    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            expected: self.expected.clone(),
            rejections: Arc::clone(&self.rejections),
        }
    }
}

/// The service [`AuthLayer`] wraps.
#[derive(Debug, Clone)]
pub struct Auth<S> {
    inner: S,
    expected: Option<Arc<[u8]>>,
    rejections: Arc<Rejections>,
}

impl<S> Auth<S> {
    /// The refusal of a request on `path` carrying `given`, if any.
    fn refusal(&self, path: &str, given: Option<&[u8]>) -> Option<Status> {
        let expected = self.expected.as_deref()?;
        if path.starts_with(HEALTH) {
            return None;
        }
        let status = match given {
            None => Status::unauthenticated(
                "no `authorization: Bearer TOKEN` header (the service's --auth-token-file)",
            ),
            Some(g) if bool::from(g.ct_eq(expected)) => return None,
            Some(_) => Status::unauthenticated("the bearer token is not this service's"),
        };
        self.rejections.tokens.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(path, "refused: {}", status.message());
        Some(status)
    }
}

impl<S, B> tower_service::Service<http::Request<B>> for Auth<S>
where
    S: tower_service::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut TaskContext<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let given = request
            .headers()
            .get(http::header::AUTHORIZATION)
            .map(|v| v.as_bytes());
        match self.refusal(request.uri().path(), given) {
            Some(status) => Box::pin(std::future::ready(Ok(status.into_http()))),
            None => Box::pin(self.inner.call(request)),
        }
    }
}

/// A client's TLS settings and token.
#[derive(Clone, Default)]
pub struct ClientSecurity {
    tls: Option<ClientTlsConfig>,
    token: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

impl std::fmt::Debug for ClientSecurity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientSecurity")
            .field("tls", &self.tls.is_some())
            .field("token", &self.token.is_some())
            .finish()
    }
}

/// The channel every client uses: the token (if any) added to each request.
pub type SecureChannel = tonic::service::interceptor::InterceptedService<Channel, Bearer>;

/// Adds `authorization: Bearer TOKEN` to each request.
#[derive(Debug, Clone)]
pub struct Bearer(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(token) = &self.0 {
            request.metadata_mut().insert("authorization", token.clone());
        }
        Ok(request)
    }
}

impl ClientSecurity {
    /// No TLS, no token.
    pub fn none() -> ClientSecurity {
        ClientSecurity::default()
    }

    pub fn load(args: &ClientSecurityArgs) -> Result<ClientSecurity> {
        let tls = match &args.tls_ca {
            Some(ca) => {
                let pem = std::fs::read(ca)
                    .with_context(|| format!("--tls-ca {}: cannot read it", ca.display()))?;
                read_certs(ca, "--tls-ca")?;
                let mut config =
                    ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(pem));
                if let Some(domain) = &args.tls_domain {
                    config = config.domain_name(domain.clone());
                }
                if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
                    read_certs(cert, "--tls-cert")?;
                    read_key(key, "--tls-key")?;
                    let identity = tonic::transport::Identity::from_pem(
                        std::fs::read(cert).with_context(|| format!("--tls-cert {}", cert.display()))?,
                        std::fs::read(key).with_context(|| format!("--tls-key {}", key.display()))?,
                    );
                    config = config.identity(identity);
                }
                Some(config)
            }
            None if args.tls_cert.is_some() || args.tls_domain.is_some() => {
                bail!(
                    "--tls-cert and --tls-domain need --tls-ca (the CA that signed the server's certificate)"
                )
            }
            None => None,
        };
        let token = match &args.auth_token_file {
            Some(path) => Some(
                format!("Bearer {}", read_token(path)?)
                    .parse()
                    .map_err(|_| anyhow!("--auth-token-file {}: not a header value", path.display()))?,
            ),
            None => None,
        };
        Ok(ClientSecurity { tls, token })
    }

    /// The endpoint of `url`: `grpc://` or `http://` plain, `grpcs://` or `https://` over
    /// TLS (which needs `--tls-ca`).
    pub fn endpoint(&self, url: &str) -> Result<Endpoint> {
        let (url, tls) = if let Some(rest) = url.strip_prefix("grpcs://") {
            (format!("https://{rest}"), true)
        } else if let Some(rest) = url.strip_prefix("grpc://") {
            (format!("http://{rest}"), false)
        } else if url.starts_with("https://") {
            (url.to_owned(), true)
        } else if url.starts_with("http://") {
            (url.to_owned(), false)
        } else {
            bail!("{url}: expected grpc://HOST:PORT or grpcs://HOST:PORT (or http://, https://)");
        };
        let endpoint = Endpoint::from_shared(url.clone()).with_context(|| format!("endpoint {url}"))?;
        match (&self.tls, tls) {
            (Some(config), true) => endpoint
                .tls_config(config.clone())
                .with_context(|| format!("TLS for {url}")),
            (None, true) => bail!("{url}: TLS needs --tls-ca (the CA that signed the server's certificate)"),
            (Some(_), false) => {
                bail!("{url}: --tls-ca is given but the endpoint is plain; use grpcs:// or https://")
            }
            (None, false) => Ok(endpoint),
        }
    }

    /// `channel` with the token on every request.
    pub fn wrap(&self, channel: Channel) -> SecureChannel {
        tonic::service::interceptor::InterceptedService::new(channel, Bearer(self.token.clone()))
    }
}

/// `health`'s flags: ask a service's `grpc.health.v1.Health`.
#[derive(Debug, Clone, clap::Args)]
pub struct HealthArgs {
    /// The service: grpc://HOST:PORT or grpcs://HOST:PORT.
    #[arg(long, value_name = "URL")]
    pub endpoint: String,
    /// The health service name to ask about ("": the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
    #[command(flatten)]
    pub security: ClientSecurityArgs,
}

/// Exits well when the endpoint reports SERVING; otherwise an error saying what it
/// reported or why it could not be asked (the `health` subcommand of every service's
/// binary, so an image needs no other probe).
pub fn probe(args: &HealthArgs) -> Result<()> {
    use tonic_health::pb::health_check_response::ServingStatus;
    let security = ClientSecurity::load(&args.security)?;
    let timeout = Duration::from_secs_f64(args.timeout.max(0.01));
    let endpoint = security
        .endpoint(&args.endpoint)?
        .connect_timeout(timeout)
        .timeout(timeout);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let channel = endpoint
            .connect()
            .await
            .with_context(|| format!("{}: cannot connect", args.endpoint))?;
        let mut client = tonic_health::pb::health_client::HealthClient::new(security.wrap(channel));
        let reply = client
            .check(tonic_health::pb::HealthCheckRequest {
                service: args.service.clone(),
            })
            .await
            .map_err(|s| anyhow!("{}: {:?}: {}", args.endpoint, s.code(), s.message()))?
            .into_inner();
        match reply.status() {
            ServingStatus::Serving => {
                println!("SERVING");
                Ok(())
            }
            other => bail!("{}: {:?} is {}", args.endpoint, args.service, other.as_str_name()),
        }
    })
}
