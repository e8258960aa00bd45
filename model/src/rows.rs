//! Visual features of views and candidates as the model reads them, and the two products
//! the follower's and the speaker's attention take of them, for features kept in f16.
//!
//! A host feature store holds f16 values. Gathering a step's panorama (64 × 36 × 2048
//! values) into a tensor, f32 or even f16, costs a copy per step that autograd holds for
//! the backward of every step of a rollout: most of the follower's memory. [`Rows`]
//! instead names each row by its offset in the store (read in place through a tensor
//! over the store's own memory) and carries the dropout as one bit per value plus the
//! mask's scale; [`rows_dot`] and [`rows_mix`] (C++ in `csrc/half_rows.cpp`, autograd
//! functions whose backward reads the same rows) take the attention's products from them
//! directly. The values are those of the f32 path up to the order of the sums: each
//! product is `scale · Σ f16 · f32` accumulated in f32.

use tch::{Device, Kind, Tensor};

/// Visual features `[B, N, D]`.
#[derive(Debug)]
pub enum Visual {
    /// f32, as the model reads them.
    Dense(Tensor),
    /// f16 rows read in place.
    Rows(Rows),
}

/// `[B, N, D]` f16 feature rows in a table: row (b, n) is the D values at
/// `offsets[b, n]` (-1: all zero), each kept where its bit of `mask` is set, times `scale`.
#[derive(Debug)]
pub struct Rows {
    table: Tensor,
    offsets: Tensor,
    mask: Option<Tensor>,
    dim: i64,
    scale: f64,
}

impl Rows {
    /// Rows of the 1-d f16 `table` at `offsets` (`[B, N]` i64), with the keep bits
    /// `mask` (bit (b·N + n)·D + d of a u8 tensor, least significant first) and `scale`.
    pub fn new(table: Tensor, offsets: Tensor, mask: Option<Tensor>, dim: i64, scale: f64) -> Rows {
        Rows {
            table,
            offsets,
            mask,
            dim,
            scale,
        }
    }

    /// Rows of a store's own values (a [`StoreTable`]): read only, through the products
    /// and [`Rows::dense`]'s copy.
    pub fn in_store(table: &StoreTable, offsets: Tensor, mask: Option<Tensor>, dim: i64, scale: f64) -> Rows {
        Rows::new(table.0.shallow_clone(), offsets, mask, dim, scale)
    }

    /// The rows of an f16 tensor `[B, N, D]`, every value kept.
    pub fn of_values(values: &Tensor, scale: f64) -> Rows {
        let (b, n, d) = values.size3().expect("[B, N, D] values");
        let offsets = Tensor::arange(b * n, (Kind::Int64, Device::Cpu)).view([b, n]) * d;
        Rows::new(values.contiguous().view([-1]), offsets, None, d, scale)
    }

    pub fn shallow_clone(&self) -> Rows {
        Rows {
            table: self.table.shallow_clone(),
            offsets: self.offsets.shallow_clone(),
            mask: self.mask.as_ref().map(Tensor::shallow_clone),
            dim: self.dim,
            scale: self.scale,
        }
    }

    /// The f32 values `[B, N, D]` the model reads (a copy; for the dense fallbacks and
    /// tests).
    pub fn dense(&self) -> Tensor {
        let (b, n) = self.offsets.size2().expect("[B, N] offsets");
        let d = self.dim;
        let real = self.offsets.ge(0);
        let start = self.offsets.clamp_min(0).view([-1, 1]);
        let index = (start + Tensor::arange(d, (Kind::Int64, Device::Cpu)).view([1, d])).view([-1]);
        let mut values = self
            .table
            .index_select(0, &index)
            .to_kind(Kind::Float)
            .view([b, n, d]);
        values *= real.unsqueeze(2).to_kind(Kind::Float);
        if let Some(mask) = &self.mask {
            let bits = Tensor::from_slice(&[1u8, 2, 4, 8, 16, 32, 64, 128]);
            let keep = mask
                .unsqueeze(1)
                .bitwise_and_tensor(&bits.unsqueeze(0))
                .ne(0)
                .view([-1])
                .narrow(0, 0, b * n * d)
                .view([b, n, d]);
            values *= keep.to_kind(Kind::Float);
        }
        values * self.scale
    }
}

impl Visual {
    /// The f32 features the model reads (a copy for [`Visual::Rows`]).
    pub fn dense(&self) -> Tensor {
        match self {
            Visual::Dense(t) => t.shallow_clone(),
            Visual::Rows(rows) => rows.dense(),
        }
    }

    pub fn shallow_clone(&self) -> Visual {
        match self {
            Visual::Dense(t) => Visual::Dense(t.shallow_clone()),
            Visual::Rows(rows) => Visual::Rows(rows.shallow_clone()),
        }
    }

    /// `[B, N]`: each row's product with `x` (`[B, D]`).
    pub fn dot(&self, x: &Tensor) -> Tensor {
        match self {
            Visual::Dense(t) => t.bmm(&x.unsqueeze(2)).squeeze_dim(2),
            Visual::Rows(rows) => rows_dot(rows, x),
        }
    }

    /// `[B, D]`: the rows weighted by `w` (`[B, N]`) and summed.
    pub fn mix(&self, w: &Tensor) -> Tensor {
        match self {
            Visual::Dense(t) => w.unsqueeze(1).bmm(t).squeeze_dim(1),
            Visual::Rows(rows) => rows_mix(rows, w),
        }
    }
}

#[allow(unsafe_code)]
mod ffi {
    use std::ffi::c_void;
    use torch_sys::C_tensor;
    unsafe extern "C" {
        pub fn envdrop_rows_dot(
            table: *const C_tensor,
            offsets: *const C_tensor,
            mask: *const C_tensor,
            x: *const C_tensor,
            scale: f64,
        ) -> *mut C_tensor;
        pub fn envdrop_rows_mix(
            table: *const C_tensor,
            offsets: *const C_tensor,
            mask: *const C_tensor,
            w: *const C_tensor,
            dim: i64,
            scale: f64,
        ) -> *mut C_tensor;
        pub fn envdrop_table(
            data: *mut c_void,
            len: i64,
            keep: *mut c_void,
            release: unsafe extern "C" fn(*mut c_void),
        ) -> *mut C_tensor;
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

    /// Drops the boxed store a table tensor kept alive.
    pub unsafe extern "C" fn release_store(keep: *mut c_void) {
        // SAFETY: `keep` is the `Box<FeatureStore>` leaked by `super::store_table`, released
        // exactly once by the tensor's deleter.
        drop(unsafe { Box::from_raw(keep.cast::<sim::features::FeatureStore>()) });
    }
}

/// An f16 store's values as a 1-d tensor over the store's own memory, which may be a
/// read-only mapping of its file. The tensor never leaves this type: safe code reads it
/// only through [`Rows::in_store`] (the C++ products and [`Rows::dense`]'s copy), so no
/// in-place operation can write into the mapping.
#[derive(Debug)]
pub struct StoreTable(Tensor);

impl StoreTable {
    pub fn shallow_clone(&self) -> StoreTable {
        StoreTable(self.0.shallow_clone())
    }

    /// Values in the table.
    pub fn len(&self) -> i64 {
        self.0.numel() as i64
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The values of an f16 store as a table over the store's own memory (no copy), which
/// keeps the store alive while any tensor or autograd node refers to it; `None` for an
/// f32 store.
#[allow(unsafe_code)]
pub fn store_table(store: &sim::features::FeatureStore) -> Option<StoreTable> {
    let values = store.as_f16()?;
    let (data, len) = (values.as_ptr().cast_mut().cast(), values.len() as i64);
    let keep = Box::into_raw(Box::new(store.clone())).cast();
    // SAFETY: `data` points at `len` f16 values owned by the store's shared backing, which
    // the leaked clone `keep` holds until the tensor's deleter releases it; libtorch only
    // reads through the tensor.
    let ptr = unsafe { ffi::envdrop_table(data, len, keep, ffi::release_store) };
    Some(StoreTable(ffi::result(ptr, "store_table")))
}

/// `[B, N]` = `scale · rows[b] · x[b]` for f32 `x` `[B, D]`; differentiable in `x`.
#[allow(unsafe_code)]
pub fn rows_dot(rows: &Rows, x: &Tensor) -> Tensor {
    let mask = rows.mask.as_ref().map_or(std::ptr::null(), |m| m.as_ptr());
    // SAFETY: every handle is a live tch tensor (or null for no mask); the C++ side checks
    // kinds, shapes and that every row lies inside the table.
    let ptr = unsafe {
        ffi::envdrop_rows_dot(
            rows.table.as_ptr(),
            rows.offsets.as_ptr(),
            mask,
            x.as_ptr(),
            rows.scale,
        )
    };
    ffi::result(ptr, "rows_dot")
}

/// `[B, D]` = `scale · Σ_n w[b, n] · rows[b, n]` for f32 `w` `[B, N]`; differentiable in
/// `w`.
#[allow(unsafe_code)]
pub fn rows_mix(rows: &Rows, w: &Tensor) -> Tensor {
    let mask = rows.mask.as_ref().map_or(std::ptr::null(), |m| m.as_ptr());
    // SAFETY: as in `rows_dot`.
    let ptr = unsafe {
        ffi::envdrop_rows_mix(
            rows.table.as_ptr(),
            rows.offsets.as_ptr(),
            mask,
            w.as_ptr(),
            rows.dim,
            rows.scale,
        )
    };
    ffi::result(ptr, "rows_mix")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn half_values(b: i64, n: i64, d: i64) -> Tensor {
        // Values exactly representable in f16, some zero.
        let v = (Tensor::randn([b, n, d], (Kind::Float, Device::Cpu)) * 64.0).round() / 64.0;
        let keep = Tensor::rand([b, n, d], (Kind::Float, Device::Cpu)).ge(0.3);
        (v * keep).to_kind(Kind::Half)
    }

    /// Both products and their gradients equal the f32 path's (bmm over the dense
    /// values), for rows scattered in a table with a zero row and a keep mask, and row
    /// lengths on and off the mask's byte boundaries and the vector width.
    #[test]
    fn row_products_and_gradients_equal_the_dense_ones() {
        tch::manual_seed(7);
        for d in [37i64, 48] {
            let (b, n) = (3i64, 5i64);
            let table = half_values(1, 40, d).view([-1]);
            let offsets: Vec<i64> = (0..b * n)
                .map(|i| if i == 4 { -1 } else { ((i * 7) % 40) * d })
                .collect();
            let bits: Vec<u8> = (0..(b * n * d + 7) / 8)
                .map(|i| (i * 37 % 251) as u8 | 0x11)
                .collect();
            let rows = Rows::new(
                table,
                Tensor::from_slice(&offsets).view([b, n]),
                Some(Tensor::from_slice(&bits)),
                d,
                (1.0f64 / 0.7) as f32 as f64,
            );
            let half = Visual::Rows(rows);
            let dense = Visual::Dense(half.dense());
            let x = Tensor::randn([b, d], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let w = Tensor::randn([b, n], (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let out_grad_dot = Tensor::randn([b, n], (Kind::Float, Device::Cpu));
            let out_grad_mix = Tensor::randn([b, d], (Kind::Float, Device::Cpu));
            let grads = |v: &Visual| {
                let (s, m) = (v.dot(&x), v.mix(&w));
                let loss = (&s * &out_grad_dot).sum(Kind::Float) + (&m * &out_grad_mix).sum(Kind::Float);
                let g = Tensor::run_backward(&[loss], &[&x, &w], false, false);
                (s.detach(), m.detach(), g[0].shallow_clone(), g[1].shallow_clone())
            };
            let (s1, m1, gx1, gw1) = grads(&half);
            let (s2, m2, gx2, gw2) = grads(&dense);
            for (a, b) in [(&s1, &s2), (&m1, &m2), (&gx1, &gx2), (&gw1, &gw2)] {
                assert!(a.allclose(b, 1e-5, 1e-5, false), "D = {d}: {a:?} vs {b:?}");
            }
            // The zero row scores 0; a value worked by hand: row (0, 0) against x.
            assert_eq!(s1.double_value(&[0, 4]), 0.0);
            let v = Vec::<f32>::try_from(half.dense().get(0).get(0)).unwrap();
            let xs = Vec::<f32>::try_from(x.get(0).detach()).unwrap();
            let by_hand: f32 = v.iter().zip(&xs).map(|(a, b)| a * b).sum::<f32>();
            assert!((s1.double_value(&[0, 0]) as f32 - by_hand).abs() < 1e-4);
        }
    }

    /// A table over a store reads the store's values in place.
    #[test]
    fn a_store_table_reads_the_stores_values() {
        let keys = vec![("s".to_owned(), "a".to_owned())];
        let values: Vec<half::f16> = (0..36 * 4).map(|i| half::f16::from_f32(i as f32 / 8.0)).collect();
        let store = sim::features::FeatureStore::from_f16(keys, 4, values).unwrap();
        let table = store_table(&store).unwrap();
        assert_eq!(table.len(), 36 * 4);
        drop(store); // the table keeps the store alive
        let rows = Rows::in_store(&table, Tensor::from_slice2(&[[8i64, -1]]), None, 4, 2.0);
        let dense = Vec::<f32>::try_from(rows.dense().view([-1])).unwrap();
        assert_eq!(dense, vec![2.0, 2.25, 2.5, 2.75, 0.0, 0.0, 0.0, 0.0]);
    }

    /// Kinds, shapes and offsets are checked on the C++ side and reported, not read out of
    /// bounds.
    #[test]
    fn bad_inputs_are_refused_with_a_message() {
        let rows = Rows::of_values(&half_values(2, 3, 8), 1.0);
        let wrong = Tensor::zeros([2, 9], (Kind::Float, Device::Cpu));
        let err = std::panic::catch_unwind(|| rows_dot(&rows, &wrong)).unwrap_err();
        let message = err.downcast_ref::<String>().unwrap();
        assert!(message.contains("rows_dot"), "{message}");
        let outside = Rows::new(
            rows.table.shallow_clone(),
            Tensor::from_slice2(&[[0i64, 45]]),
            None,
            8,
            1.0,
        );
        let w = Tensor::zeros([1, 2], (Kind::Float, Device::Cpu));
        let err = std::panic::catch_unwind(|| rows_mix(&outside, &w)).unwrap_err();
        let message = err.downcast_ref::<String>().unwrap();
        assert!(message.contains("does not fit"), "{message}");
    }
}
