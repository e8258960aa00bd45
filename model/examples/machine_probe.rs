//! How fast this machine's libtorch is today, apart from any model: a [64, 2048] × [2048,
//! 2048] f32 product (the size of the follower's and speaker's LSTM products) at 1 and 2
//! threads, in GFLOP/s, and the cost of one tiny op (a [64, 8] add: libtorch's dispatch and
//! allocation). A virtual machine's floating-point speed moves from day to day while its
//! compile speed does not; a timing recorded in `docs/results/` is comparable with another
//! only when this probe agrees on both days.
//! `cargo run --release -p model --example machine_probe`.
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn main() {
    let options = (Kind::Float, Device::Cpu);
    let (rows, width) = (64, 2048);
    let a = Tensor::randn([rows, width], options);
    let w = Tensor::randn([width, width], options);
    let small = Tensor::randn([64, 8], options);
    for threads in [1, 2] {
        tch::set_num_threads(threads);
        for _ in 0..20 {
            let _ = a.matmul(&w);
        }
        let products = 300;
        let start = Instant::now();
        for _ in 0..products {
            let _ = a.matmul(&w);
        }
        let seconds = start.elapsed().as_secs_f64() / f64::from(products);
        let flops = 2.0 * (rows * width * width) as f64;
        let ops = 100_000;
        let start = Instant::now();
        for _ in 0..ops {
            let _ = &small + &small;
        }
        let op_us = start.elapsed().as_secs_f64() * 1e6 / f64::from(ops);
        println!(
            "{threads} thread(s): product {:.2} ms, {:.1} GFLOP/s; tiny op {op_us:.2} µs",
            seconds * 1e3,
            flops / seconds / 1e9
        );
    }
}
