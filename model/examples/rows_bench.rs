//! Times the follower's attention products over paper-size panoramas ([64, 36, 2048]) as
//! a rollout meets them, 26 steps of distinct features, forward then backward: f32 `bmm`
//! against the f16 rows kernels of `model::rows`. Prints milliseconds per step.
//! `cargo run --release -p model --example rows_bench [threads]`.
use model::rows::{Rows, Visual};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn main() {
    let threads = std::env::args().nth(1).map_or(2, |t| t.parse().expect("threads"));
    tch::set_num_threads(threads);
    let (b, n, d, steps) = (64, 36, 2048, 26);
    let halves: Vec<Tensor> = (0..steps)
        .map(|_| Tensor::randn([b, n, d], (Kind::Float, Device::Cpu)).to_kind(Kind::Half))
        .collect();
    let time = |name: &str, visual: &dyn Fn(usize) -> Visual| {
        let x = Tensor::randn([b, d], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let rounds = 5;
        let start = Instant::now();
        for _ in 0..rounds {
            let mut total = Tensor::zeros([], (Kind::Float, Device::Cpu));
            for step in 0..steps {
                let v = visual(step);
                total += v.mix(&v.dot(&x).softmax(1, Kind::Float)).sum(Kind::Float);
            }
            total.backward();
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / (rounds * steps) as f64;
        println!("{name}: {ms:.3} ms per step (forward and backward, {threads} threads)");
    };
    let dense: Vec<Tensor> = halves.iter().map(|h| h.to_kind(Kind::Float) * 1.25).collect();
    for _ in 0..2 {
        time("f32 bmm", &|s| Visual::Dense(dense[s].shallow_clone()));
        time("f16 rows", &|s| Visual::Rows(Rows::of_values(&halves[s], 1.25)));
    }
}
