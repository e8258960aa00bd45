//! Visual features of views and candidates as the model reads them, and the two products
//! the follower's attention takes of them, for features kept in f16.
//!
//! A host feature store holds f16 values. Converting a step's panorama to f32 (64 × 36 ×
//! 2048 values) doubles the bytes every attention product reads, and autograd holds that
//! f32 copy for the backward of every step of a rollout: about 19 MB per step, most of the
//! follower's memory. [`Visual::Half`] keeps the f16 values (zero where dropout removed
//! one) and the dropout's scale; [`rows_dot`] and [`rows_mix`] (C++ in `csrc/half_rows.cpp`,
//! autograd functions whose backward reads the same f16 rows) take the attention's
//! products from them directly. The values are those of the f32 path up to the order of
//! the sums: each product is `scale · Σ f16 · f32` accumulated in f32.

use tch::{Kind, Tensor};

/// Visual features `[B, N, D]`.
#[derive(Debug)]
pub enum Visual {
    /// f32, as the model reads them.
    Dense(Tensor),
    /// f16 values, zero where a dropout mask removed one, and the mask's scale: the model
    /// reads `scale · values`.
    Half { values: Tensor, scale: f64 },
}

impl Visual {
    /// The f32 features the model reads (a copy for [`Visual::Half`]).
    pub fn dense(&self) -> Tensor {
        match self {
            Visual::Dense(t) => t.shallow_clone(),
            Visual::Half { values, scale } => values.to_kind(Kind::Float) * *scale,
        }
    }

    /// `[B, N]`: each row's product with `x` (`[B, D]`).
    pub fn dot(&self, x: &Tensor) -> Tensor {
        match self {
            Visual::Dense(t) => t.bmm(&x.unsqueeze(2)).squeeze_dim(2),
            Visual::Half { values, scale } => rows_dot(values, x, *scale),
        }
    }

    /// `[B, D]`: the rows weighted by `w` (`[B, N]`) and summed.
    pub fn mix(&self, w: &Tensor) -> Tensor {
        match self {
            Visual::Dense(t) => w.unsqueeze(1).bmm(t).squeeze_dim(1),
            Visual::Half { values, scale } => rows_mix(values, w, *scale),
        }
    }
}

#[allow(unsafe_code)]
mod ffi {
    use torch_sys::C_tensor;
    unsafe extern "C" {
        pub fn envdrop_rows_dot(values: *const C_tensor, x: *const C_tensor, scale: f64) -> *mut C_tensor;
        pub fn envdrop_rows_mix(values: *const C_tensor, w: *const C_tensor, scale: f64) -> *mut C_tensor;
        pub fn envdrop_rows_error() -> *const std::ffi::c_char;
    }

    /// The tensor a call returned, or a panic with the C++ side's message.
    pub fn result(ptr: *mut C_tensor, what: &str) -> tch::Tensor {
        if ptr.is_null() {
            // SAFETY: the C++ side keeps the last message alive until its next call on this
            // thread.
            let message = unsafe { std::ffi::CStr::from_ptr(envdrop_rows_error()) };
            panic!("{what}: {}", message.to_string_lossy());
        }
        // SAFETY: a non-null result is a fresh `at::Tensor*` allocated with `new`, as tch's
        // own handles are; the returned Tensor owns and frees it.
        unsafe { tch::Tensor::from_ptr(ptr) }
    }
}

/// `[B, N]` = `scale · values[b] · x[b]` for f16 `values` `[B, N, D]` and f32 `x` `[B, D]`;
/// differentiable in `x`.
#[allow(unsafe_code)]
pub fn rows_dot(values: &Tensor, x: &Tensor, scale: f64) -> Tensor {
    // SAFETY: both handles are live tch tensors; the C++ side checks kinds and shapes.
    let ptr = unsafe { ffi::envdrop_rows_dot(values.as_ptr(), x.as_ptr(), scale) };
    ffi::result(ptr, "rows_dot")
}

/// `[B, D]` = `scale · Σ_n w[b, n] · values[b, n]` for f16 `values` `[B, N, D]` and f32 `w`
/// `[B, N]`; differentiable in `w`.
#[allow(unsafe_code)]
pub fn rows_mix(values: &Tensor, w: &Tensor, scale: f64) -> Tensor {
    // SAFETY: as in `rows_dot`.
    let ptr = unsafe { ffi::envdrop_rows_mix(values.as_ptr(), w.as_ptr(), scale) };
    ffi::result(ptr, "rows_mix")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn half_rows(b: i64, n: i64, d: i64) -> Tensor {
        // Values exactly representable in f16, some zero (dropped).
        let v = (Tensor::randn([b, n, d], (Kind::Float, Device::Cpu)) * 64.0).round() / 64.0;
        let keep = Tensor::rand([b, n, d], (Kind::Float, Device::Cpu)).ge(0.3);
        (v * keep).to_kind(Kind::Half)
    }

    /// Both products and their gradients equal the f32 path's (bmm over `scale · values`),
    /// with a row length that is not a multiple of the vector width.
    #[test]
    fn half_products_and_gradients_equal_the_dense_ones() {
        tch::manual_seed(7);
        let (b, n, d) = (3, 5, 37);
        let scale = (1.0f64 / 0.7) as f32 as f64;
        let values = half_rows(b, n, d);
        let half = Visual::Half {
            values: values.shallow_clone(),
            scale,
        };
        let dense = Visual::Dense(half.dense());
        let mut x = Tensor::randn([b, d], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut w = Tensor::randn([b, n], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let out_grad_dot = Tensor::randn([b, n], (Kind::Float, Device::Cpu));
        let out_grad_mix = Tensor::randn([b, d], (Kind::Float, Device::Cpu));
        let mut grads = |v: &Visual| {
            let (s, m) = (v.dot(&x), v.mix(&w));
            let loss = (&s * &out_grad_dot).sum(Kind::Float) + (&m * &out_grad_mix).sum(Kind::Float);
            x.zero_grad();
            w.zero_grad();
            loss.backward();
            (s.detach(), m.detach(), x.grad().copy(), w.grad().copy())
        };
        let (s1, m1, gx1, gw1) = grads(&half);
        let (s2, m2, gx2, gw2) = grads(&dense);
        for (a, b) in [(&s1, &s2), (&m1, &m2), (&gx1, &gx2), (&gw1, &gw2)] {
            assert!(a.allclose(b, 1e-5, 1e-5, false), "{a:?} vs {b:?}");
        }
        // A value worked by hand: row (0, 0) against x.
        let v = Vec::<f32>::try_from(values.get(0).get(0).to_kind(Kind::Float)).unwrap();
        let xs = Vec::<f32>::try_from(x.get(0).detach()).unwrap();
        let by_hand: f32 = scale as f32 * v.iter().zip(&xs).map(|(a, b)| a * b).sum::<f32>();
        assert!((s1.double_value(&[0, 0]) as f32 - by_hand).abs() < 1e-4);
    }

    /// Kinds and shapes are checked on the C++ side and reported, not read out of bounds.
    #[test]
    fn bad_inputs_are_refused_with_a_message() {
        let values = half_rows(2, 3, 8);
        let wrong = Tensor::zeros([2, 9], (Kind::Float, Device::Cpu));
        let err = std::panic::catch_unwind(|| rows_dot(&values, &wrong, 1.0)).unwrap_err();
        let message = err.downcast_ref::<String>().unwrap();
        assert!(message.contains("rows_dot"), "{message}");
        let f32_values = values.to_kind(Kind::Float);
        let w = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
        let err = std::panic::catch_unwind(|| rows_mix(&f32_values, &w, 1.0)).unwrap_err();
        let message = err.downcast_ref::<String>().unwrap();
        assert!(message.contains("f16"), "{message}");
    }
}
