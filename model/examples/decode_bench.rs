//! Times the speaker's greedy decode as back translation meets it: a fresh paper-size
//! speaker (it never writes `<EOS>`, so every decode runs to the word limit) over random
//! route contexts of 7 steps, batches of 64 and 128 routes. Prints milliseconds per
//! decode step.
//! `cargo run --release -p model --example decode_bench [threads] [vocab]`.
use model::speaker::{Decoding, RouteContext, Speaker, SpeakerConfig};
use std::time::Instant;
use tch::{Device, Kind, Tensor, nn};

fn main() {
    let mut args = std::env::args().skip(1);
    let threads = args.next().map_or(2, |t| t.parse().expect("threads"));
    let vocab = args.next().map_or(991, |v| v.parse().expect("vocab"));
    tch::set_num_threads(threads);
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), SpeakerConfig::paper(vocab, 2048));
    for _ in 0..2 {
        for batch in [64, 128] {
            let context = RouteContext {
                states: Tensor::randn([batch, 7, 512], (Kind::Float, Device::Cpu)),
                padding: Tensor::zeros([batch, 7], (Kind::Bool, Device::Cpu)),
            };
            let start = Instant::now();
            let written = speaker.write(&context, Decoding::Greedy);
            let steps = written.iter().map(|w| w.tokens.len() + 1).max().unwrap_or(1);
            let ms = start.elapsed().as_secs_f64() * 1e3 / steps as f64;
            println!(
                "batch {batch}: {ms:.3} ms per decode step over {steps} steps ({threads} threads, vocabulary {vocab})"
            );
        }
    }
}
