//! The model worker's life: a panicking model thread ends the service's life, and the
//! admission queue then answers UNAVAILABLE (before: RESOURCE_EXHAUSTED when full).

use std::sync::Arc;

use serving::ServiceMetrics;
use serving::worker::{Admission, Life, spawn};

#[test]
fn a_panicking_model_thread_ends_the_life_and_admission_turns_unavailable() {
    let life = Life::new();
    let metrics = ServiceMetrics::new("test");
    let (admission, jobs) = Admission::<u32>::new(1, Arc::clone(&metrics), Arc::clone(&life), "test");
    admission.admit(1).unwrap();
    assert_eq!(
        admission.admit(2).unwrap_err().code(),
        tonic::Code::ResourceExhausted,
        "a full queue"
    );
    std::thread::scope(|scope| {
        let handle = spawn(scope, "doomed", &life, move || {
            let _ = jobs.recv();
            panic!("killed by the test");
        })
        .unwrap();
        assert!(handle.join().is_err());
    });
    assert!(!life.is_alive());
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap();
    runtime
        .block_on(async { tokio::time::timeout(std::time::Duration::from_secs(5), life.ended()).await })
        .expect("the life ended");
    let refused = admission.admit(3).unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unavailable);
    assert!(refused.message().contains("model thread"), "{refused}");
    assert_eq!(metrics.queue_depth.get(), 1, "the one job taken is still counted");
}
