//! The actor's client of the speaker service (`vln.v1.Speaker`) for back-translation
//! orders: each episode's route goes out, under the speaker's side of the order's draw,
//! greedy and isolated (decoded as its own batch, so the words and log-probabilities are
//! the in-process speaker's), and its instruction comes back as the follower's tokens.

use anyhow::{Context, Result, bail};
use proto::v1;
use proto::v1::speaker_client::SpeakerClient;
use proto::{WorkOrder, draw_to_wire};
use serving::security::{ClientSecurity, SecureChannel};

/// Where the learner's speaker service is and which checkpoint it must serve.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SpeakerUse {
    /// `grpc://HOST:PORT` or `grpcs://HOST:PORT` (or `http(s)://`).
    pub endpoint: String,
    /// The version the service must report (`<iteration>-<weights hash>`).
    pub version: String,
}

/// A blocking client on its own small runtime (the actor loop is synchronous).
#[derive(Debug)]
pub struct SpeakerLink {
    runtime: tokio::runtime::Runtime,
    client: SpeakerClient<SecureChannel>,
    version: String,
}

impl SpeakerLink {
    /// Connects to the service `to` names, with this actor's TLS settings and token.
    pub fn connect(to: &SpeakerUse, security: &ClientSecurity) -> Result<SpeakerLink> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let channel = runtime
            .block_on(
                security
                    .endpoint(&to.endpoint)?
                    .connect_timeout(std::time::Duration::from_secs(10))
                    .http2_keep_alive_interval(serving::KEEPALIVE.0)
                    .keep_alive_timeout(serving::KEEPALIVE.1)
                    .connect(),
            )
            .with_context(|| format!("connecting to the speaker service at {}", to.endpoint))?;
        Ok(SpeakerLink {
            runtime,
            client: SpeakerClient::new(security.wrap(channel))
                .max_decoding_message_size(serving::MAX_MESSAGE)
                .max_encoding_message_size(serving::MAX_MESSAGE),
            version: to.version.clone(),
        })
    }

    /// The instruction tokens of every episode of a back-translation order, in order.
    pub fn speak(&mut self, order: &WorkOrder) -> Result<Vec<Vec<i64>>> {
        let request = v1::SpeakRequest {
            routes: order
                .episodes
                .iter()
                .map(|e| v1::Route {
                    scan: e.scan.clone(),
                    path: e.path.clone(),
                    heading: e.heading,
                })
                .collect(),
            draw: order.environment.as_ref().map(draw_to_wire),
            decoding: v1::SpeakDecoding::Greedy as i32,
            isolated: true,
            ..Default::default()
        };
        let reply = self
            .runtime
            .block_on(self.client.speak(request))
            .with_context(|| format!("order {}: the speaker service", order.id))?
            .into_inner();
        if reply.model_version != self.version {
            bail!(
                "order {}: the speaker service serves version {}, the learner's speaker is {}",
                order.id,
                reply.model_version,
                self.version
            );
        }
        if reply.instructions.len() != order.episodes.len() {
            bail!(
                "order {}: {} instructions for {} routes",
                order.id,
                reply.instructions.len(),
                order.episodes.len()
            );
        }
        Ok(reply
            .instructions
            .into_iter()
            .map(|i| actor::speak::instruction_tokens(i.tokens))
            .collect())
    }
}
