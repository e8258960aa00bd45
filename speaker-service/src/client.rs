//! A small client of `vln.v1.Speaker`: `speaker-service speak --endpoint URL` writes a
//! split's instructions through the service into the same R2R-format file `evaluator
//! speak` writes in-process, and scores it with the same BLEU-4.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use proto::v1;
use proto::v1::speaker_client::SpeakerClient;
use serving::security::{ClientSecurity, SecureChannel};
use sim::World;
use sim::dataset::Split;

/// Connects to `endpoint` (`http://HOST:PORT`), waiting up to 10 s.
pub async fn connect(endpoint: &str, security: &ClientSecurity) -> Result<SpeakerClient<SecureChannel>> {
    let channel = security
        .endpoint(endpoint)
        .with_context(|| format!("--endpoint {endpoint}: not a URL like grpc://127.0.0.1:50052"))?
        .connect_timeout(Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("--endpoint {endpoint}: cannot connect"))?;
    Ok(SpeakerClient::new(security.wrap(channel))
        .max_decoding_message_size(serving::MAX_MESSAGE)
        .max_encoding_message_size(serving::MAX_MESSAGE))
}

/// The wire route of a split's route.
pub fn route(world: &World, r: &sim::dataset::Route) -> v1::Route {
    let scan = world.scan(r.scan);
    v1::Route {
        scan: scan.name().to_owned(),
        path: r.path.iter().map(|&v| scan.viewpoint_id(v).to_owned()).collect(),
        heading: r.heading,
    }
}

/// What `speaker-service speak` does.
#[derive(Debug, Clone)]
pub struct SpeakSplit {
    pub data_dir: PathBuf,
    pub split: String,
    /// The request's draw, decoding, temperature, seed and beam (its routes are filled in).
    pub template: v1::SpeakRequest,
    /// Routes per request.
    pub per_request: usize,
    pub out: PathBuf,
}

/// Speaks every route of the split through the service (requests of `per_request`
/// routes, all in flight at once), writes the file and returns (BLEU-4, paths).
pub async fn speak_split(client: &SpeakerClient<SecureChannel>, s: &SpeakSplit) -> Result<(f64, usize)> {
    let source = sim::world::split_path(&s.data_dir, &s.split);
    let world = World::load_scans(&s.data_dir, &Split::scans_in(&source)?)?;
    let split = Split::load(&s.data_dir, &s.split, &world)?;
    let routes: Vec<v1::Route> = split.routes.iter().map(|r| route(&world, r)).collect();
    let mut tasks = Vec::new();
    for chunk in routes.chunks(s.per_request.max(1)) {
        let mut client = client.clone();
        let request = v1::SpeakRequest {
            routes: chunk.to_vec(),
            ..s.template.clone()
        };
        tasks.push(tokio::spawn(async move { client.speak(request).await }));
    }
    let mut texts = Vec::with_capacity(routes.len());
    for t in tasks {
        let reply = t.await?.context("Speak")?.into_inner();
        texts.extend(reply.instructions.into_iter().map(|i| i.text));
    }
    let candidates: Vec<Vec<String>> = texts
        .iter()
        .map(|t| t.split_whitespace().map(str::to_owned).collect())
        .collect();
    let bleu = actor::speak::bleu_against(&split, &candidates);
    sim::dataset::write_with_instructions(&source, &s.out, texts)?;
    Ok((bleu.bleu, split.routes.len()))
}

/// The default output of a split spoken through the service.
pub fn default_out(split: &str) -> PathBuf {
    Path::new(".").join(format!("R2R_{split}_speaker.json"))
}
