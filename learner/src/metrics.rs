//! The learner's Prometheus metrics (`--metrics-addr ADDR`, prefix `envdrop_learner_`):
//! iterations, records received / applied / dropped / duplicate, orders reassigned,
//! episode-steps per second, the policy lag of applied records, the queue depth, the
//! snapshot's bytes and build time, and the actors alive.

use std::sync::Arc;
use std::sync::atomic::AtomicU64;

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

#[derive(Debug)]
pub struct LearnerMetrics {
    registry: Registry,
    pub iterations: Counter,
    pub records_received: Counter,
    pub records_applied: Counter,
    pub records_dropped: Counter,
    pub records_duplicate: Counter,
    pub orders_reassigned: Counter,
    pub episode_steps_per_second: Gauge<f64, AtomicU64>,
    pub policy_lag: Histogram,
    pub queue_depth: Gauge,
    pub snapshot_bytes: Gauge,
    pub snapshot_seconds: Histogram,
    pub actors_alive: Gauge,
    /// Connections whose TLS handshake the Rollout server refused.
    pub refused_handshakes: Counter,
    /// Requests the Rollout server refused for a missing or wrong token.
    pub refused_tokens: Counter,
}

impl Default for LearnerMetrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("envdrop_learner");
        let m = LearnerMetrics {
            iterations: Counter::default(),
            records_received: Counter::default(),
            records_applied: Counter::default(),
            records_dropped: Counter::default(),
            records_duplicate: Counter::default(),
            orders_reassigned: Counter::default(),
            episode_steps_per_second: Gauge::default(),
            policy_lag: Histogram::new([0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0]),
            queue_depth: Gauge::default(),
            snapshot_bytes: Gauge::default(),
            snapshot_seconds: Histogram::new([0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5, 1.0]),
            actors_alive: Gauge::default(),
            refused_handshakes: Counter::default(),
            refused_tokens: Counter::default(),
            registry: Registry::default(),
        };
        registry.register("iterations", "Training iterations done", m.iterations.clone());
        registry.register(
            "records_received",
            "Trajectory records received from actors",
            m.records_received.clone(),
        );
        registry.register(
            "records_applied",
            "Records applied to the loss",
            m.records_applied.clone(),
        );
        registry.register(
            "records_dropped",
            "Records dropped: invalid, or older than --max-lag",
            m.records_dropped.clone(),
        );
        registry.register(
            "refused_handshakes",
            "Connections refused in the TLS handshake (unknown CA, expired, no client certificate)",
            m.refused_handshakes.clone(),
        );
        registry.register(
            "refused_tokens",
            "Requests refused for a missing or wrong bearer token",
            m.refused_tokens.clone(),
        );
        registry.register(
            "records_duplicate",
            "Second submissions of an answered order",
            m.records_duplicate.clone(),
        );
        registry.register(
            "orders_reassigned",
            "Work orders given to another actor after --actor-timeout",
            m.orders_reassigned.clone(),
        );
        registry.register(
            "episode_steps_per_second",
            "Episode steps trained on per second over the run",
            m.episode_steps_per_second.clone(),
        );
        registry.register(
            "policy_lag",
            "Learner version minus the record's policy version, per applied record",
            m.policy_lag.clone(),
        );
        registry.register(
            "queue_depth",
            "Work orders queued, not yet taken",
            m.queue_depth.clone(),
        );
        registry.register(
            "snapshot_bytes",
            "Bytes of one policy snapshot",
            m.snapshot_bytes.clone(),
        );
        registry.register(
            "snapshot_seconds",
            "Seconds to build and publish one snapshot",
            m.snapshot_seconds.clone(),
        );
        registry.register(
            "actors_alive",
            "Actors heard from within --actor-timeout",
            m.actors_alive.clone(),
        );
        LearnerMetrics { registry, ..m }
    }
}

impl LearnerMetrics {
    /// The OpenMetrics text of every metric.
    pub fn render(&self) -> String {
        let mut out = String::new();
        encode(&mut out, &self.registry).expect("writing to a String");
        out
    }

    /// Serves the metrics at `http://addr/metrics`.
    pub fn serve(self: &Arc<Self>, addr: std::net::SocketAddr) -> anyhow::Result<std::net::SocketAddr> {
        let me = Arc::clone(self);
        transport::exporter::serve(addr, Arc::new(move || me.render()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_format_carries_every_metric_with_its_value() {
        let m = LearnerMetrics::default();
        m.records_applied.inc_by(3);
        m.records_dropped.inc();
        m.policy_lag.observe(2.0);
        m.actors_alive.set(4);
        let text = m.render();
        for line in [
            "envdrop_learner_records_applied_total 3",
            "envdrop_learner_records_dropped_total 1",
            "envdrop_learner_policy_lag_bucket{le=\"1.0\"} 0",
            "envdrop_learner_policy_lag_bucket{le=\"2.0\"} 1",
            "envdrop_learner_actors_alive 4",
            "envdrop_learner_iterations_total 0",
            "# EOF",
        ] {
            assert!(text.lines().any(|l| l == line), "{line} in\n{text}");
        }
        // Served over HTTP.
        let m = Arc::new(m);
        let addr = m.serve("127.0.0.1:0".parse().unwrap()).unwrap();
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        use std::io::{Read, Write};
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut reply = String::new();
        s.read_to_string(&mut reply).unwrap();
        assert!(reply.starts_with("HTTP/1.1 200 OK"), "{reply}");
        assert!(reply.contains("envdrop_learner_records_applied_total 3"));
    }
}
