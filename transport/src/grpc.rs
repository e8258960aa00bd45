//! The gRPC transport: the learner serves `vln.v1.Rollout` (and `grpc.health.v1.Health`)
//! over its [`Intake`]; [`GrpcLink`] is the actor's client. Snapshots stream in chunks of
//! [`CHUNK`] bytes, so no message comes near tonic's limits; the limits are raised anyway
//! to [`MAX_MESSAGE`] for large batches of records.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use actor::Trajectory;
use anyhow::Context;
use proto::v1::rollout_client::RolloutClient;
use proto::v1::rollout_server::{Rollout, RolloutServer};
use proto::{WorkOrder, v1};
use serving::security::{ClientSecurity, SecureChannel};
use tokio_stream::Stream;
use tonic::{Code, Request, Response, Status};

use crate::intake::Intake;
use crate::link::{ActorLink, Hello, LinkError, Welcome};
use crate::snapshot::{Snapshot, SnapshotView};

/// Bytes of snapshot per streamed message.
pub const CHUNK: usize = 1 << 20;
/// Largest message either side takes.
pub const MAX_MESSAGE: usize = 64 << 20;

fn status(e: LinkError) -> Status {
    match e {
        LinkError::Refused(m) => Status::failed_precondition(m),
        LinkError::StaleRun => Status::not_found("unknown actor or run: register again"),
        LinkError::Unavailable(m) => Status::unavailable(m),
        LinkError::Invalid(m) => Status::invalid_argument(m),
        LinkError::Finished => Status::aborted("the learner's run is over"),
    }
}

fn link_error(s: Status) -> LinkError {
    match s.code() {
        Code::FailedPrecondition => LinkError::Refused(s.message().to_owned()),
        Code::NotFound => LinkError::StaleRun,
        Code::InvalidArgument => LinkError::Invalid(s.message().to_owned()),
        Code::Aborted => LinkError::Finished,
        _ => LinkError::Unavailable(format!("{:?}: {}", s.code(), s.message())),
    }
}

/// `vln.v1.Rollout` over an intake.
#[derive(Debug, Clone)]
pub struct RolloutService {
    intake: Arc<Intake>,
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::SnapshotChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Rollout for RolloutService {
    async fn register(
        &self,
        request: Request<v1::RegisterRequest>,
    ) -> Result<Response<v1::RegisterReply>, Status> {
        let hello = Hello::from(request.into_inner());
        let w = self.intake.register(&hello).map_err(status)?;
        Ok(Response::new(v1::RegisterReply::from(w)))
    }

    type GetSnapshotStream = ChunkStream;

    async fn get_snapshot(
        &self,
        request: Request<v1::SnapshotRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        let r = request.into_inner();
        let snapshot = self
            .intake
            .snapshot(r.actor_id, &r.run, r.min_version)
            .map_err(status)?
            .ok_or_else(|| Status::unavailable(format!("no snapshot at version {} yet", r.min_version)))?;
        let total = snapshot.len();
        let chunks: Vec<Result<v1::SnapshotChunk, Status>> = (0..total.div_ceil(CHUNK).max(1))
            .map(|k| {
                let start = k * CHUNK;
                let end = (start + CHUNK).min(total);
                Ok(v1::SnapshotChunk {
                    version: snapshot.version,
                    total_bytes: total as u64,
                    offset: start as u64,
                    data: snapshot.blob[start..end].to_vec(),
                })
            })
            .collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    async fn next_order(
        &self,
        request: Request<v1::OrderRequest>,
    ) -> Result<Response<v1::OrderReply>, Status> {
        let r = request.into_inner();
        let wait = Duration::from_millis(u64::from(r.wait_ms.min(10_000)));
        let order = self
            .intake
            .take_async(r.actor_id, &r.run, wait)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::OrderReply {
            order: order.as_ref().map(v1::WorkOrder::from),
        }))
    }

    async fn submit(&self, request: Request<v1::Submission>) -> Result<Response<v1::SubmitReply>, Status> {
        let duplicate = self.intake.submit_wire(request.into_inner()).map_err(status)?;
        Ok(Response::new(v1::SubmitReply { duplicate }))
    }
}

/// A running server; stops when dropped.
#[derive(Debug)]
pub struct Server {
    pub addr: SocketAddr,
    shutdown: Option<tokio::sync::watch::Sender<bool>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(true);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Serves `vln.v1.Rollout` over `intake` on `listen` (port 0: any free port), on its own
/// threads; `security` says who may call (TLS, mutual TLS, the token; health needs none).
pub fn serve(
    intake: Arc<Intake>,
    listen: SocketAddr,
    security: &serving::security::ServerSecurity,
) -> anyhow::Result<Server> {
    let security = security.clone();
    let listener = std::net::TcpListener::bind(listen).with_context(|| format!("binding {listen}"))?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("rollout-grpc")
        .enable_all()
        .build()?;
    let (tx, rx) = tokio::sync::watch::channel(false);
    let thread = std::thread::Builder::new()
        .name("rollout-server".into())
        .spawn(move || {
            runtime.block_on(async move {
                let listener = match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => l,
                    Err(e) => {
                        tracing::error!("rollout server: {e}");
                        return;
                    }
                };
                let (reporter, health) = tonic_health::server::health_reporter();
                reporter.set_serving::<RolloutServer<RolloutService>>().await;
                let service = RolloutServer::new(RolloutService { intake })
                    .max_decoding_message_size(MAX_MESSAGE)
                    .max_encoding_message_size(MAX_MESSAGE);
                let mut stopping = rx.clone();
                let served = serving::server(&security)
                    .add_service(health)
                    .add_service(service)
                    .serve_with_incoming_shutdown(security.incoming(listener), async move {
                        let _ = stopping.changed().await;
                    });
                // Graceful shutdown waits for clients to hang up; a second is enough.
                let mut deadline = rx;
                tokio::select! {
                    r = served => if let Err(e) = r {
                        tracing::error!("rollout server: {e}");
                    },
                    _ = async move {
                        let _ = deadline.changed().await;
                        tokio::time::sleep(Duration::from_secs(1)).await;
                    } => {}
                }
            });
            runtime.shutdown_background();
        })?;
    tracing::info!("serving vln.v1.Rollout on {addr}");
    Ok(Server {
        addr,
        shutdown: Some(tx),
        thread: Some(thread),
    })
}

/// The actor's gRPC client. Connects lazily, so a learner that is not up yet (or
/// restarting) is an [`LinkError::Unavailable`] to retry, not a failure.
#[derive(Debug)]
pub struct GrpcLink {
    runtime: tokio::runtime::Runtime,
    client: RolloutClient<SecureChannel>,
    session: Option<(u32, String)>,
    latest: Option<Snapshot>,
}

impl GrpcLink {
    /// `url`: `grpc://HOST:PORT` (or `http://`), `grpcs://HOST:PORT` (or `https://`) over
    /// TLS; HOST may be a DNS name (resolved again at each reconnection).
    pub fn new(url: &str, security: &ClientSecurity) -> anyhow::Result<GrpcLink> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        // A learner gone without a FIN (its host down, a network cut) fails the call in
        // flight within the keepalive's timeout; the worker then reconnects and registers.
        let endpoint = security
            .endpoint(url)
            .with_context(|| format!("learner address {url}"))?
            .connect_timeout(Duration::from_secs(2))
            .http2_keep_alive_interval(serving::KEEPALIVE.0)
            .keep_alive_timeout(serving::KEEPALIVE.1)
            .keep_alive_while_idle(true)
            .tcp_nodelay(true);
        let channel = {
            let _guard = runtime.enter();
            endpoint.connect_lazy()
        };
        let client = RolloutClient::new(security.wrap(channel))
            .max_decoding_message_size(MAX_MESSAGE)
            .max_encoding_message_size(MAX_MESSAGE);
        Ok(GrpcLink {
            runtime,
            client,
            session: None,
            latest: None,
        })
    }

    fn session(&self) -> Result<(u32, String), LinkError> {
        self.session.clone().ok_or(LinkError::StaleRun)
    }
}

impl ActorLink for GrpcLink {
    fn register(&mut self, hello: &Hello) -> Result<Welcome, LinkError> {
        let request = v1::RegisterRequest::from(hello);
        let mut client = self.client.clone();
        let r = self
            .runtime
            .block_on(client.register(request))
            .map_err(link_error)?
            .into_inner();
        self.session = Some((r.actor_id, r.run.clone()));
        Ok(Welcome::from(r))
    }

    fn snapshot(&mut self, min_version: u64) -> Result<Option<SnapshotView<'_>>, LinkError> {
        let (actor_id, run) = self.session()?;
        let mut client = self.client.clone();
        let result = self.runtime.block_on(async move {
            let mut stream = client
                .get_snapshot(v1::SnapshotRequest {
                    actor_id,
                    min_version,
                    run,
                })
                .await?
                .into_inner();
            let mut blob: Vec<u8> = Vec::new();
            let mut version = None;
            while let Some(chunk) = stream.message().await? {
                if chunk.offset as usize != blob.len() || version.is_some_and(|v| v != chunk.version) {
                    return Err(Status::data_loss("snapshot chunks out of order"));
                }
                if blob.is_empty() {
                    blob.reserve(chunk.total_bytes as usize);
                }
                version = Some(chunk.version);
                blob.extend_from_slice(&chunk.data);
                if blob.len() as u64 == chunk.total_bytes {
                    break;
                }
            }
            Ok(blob)
        });
        match result {
            Ok(blob) => {
                let s = Snapshot::from_blob(blob).map_err(|e| LinkError::Invalid(e.to_string()))?;
                Ok(Some(self.latest.insert(s).view()))
            }
            Err(s) if s.code() == Code::Unavailable && s.message().starts_with("no snapshot") => Ok(None),
            Err(s) => Err(link_error(s)),
        }
    }

    fn next_order(&mut self, wait: Duration) -> Result<Option<WorkOrder>, LinkError> {
        let (actor_id, run) = self.session()?;
        let mut client = self.client.clone();
        let mut request = Request::new(v1::OrderRequest {
            actor_id,
            run,
            wait_ms: wait.as_millis().min(10_000) as u32,
        });
        request.set_timeout(wait + Duration::from_secs(10));
        let r = self
            .runtime
            .block_on(client.next_order(request))
            .map_err(link_error)?
            .into_inner();
        r.order
            .map(WorkOrder::try_from)
            .transpose()
            .map_err(|e| LinkError::Invalid(e.to_string()))
    }

    fn submit(&mut self, order_id: u64, trajectory: &Trajectory) -> Result<bool, LinkError> {
        let (actor_id, run) = self.session()?;
        let mut client = self.client.clone();
        let request = v1::Submission {
            actor_id,
            run,
            order_id,
            trajectory: Some(v1::Trajectory::from(trajectory)),
        };
        let r = self
            .runtime
            .block_on(client.submit(request))
            .map_err(link_error)?
            .into_inner();
        Ok(r.duplicate)
    }
}
