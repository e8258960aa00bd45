//! A policy snapshot: every named variable of the follower, as one byte blob that every
//! transport carries unchanged — a `vln.v1.SnapshotHeader`'s length (u32 little-endian),
//! the header, then each tensor's f32 values back to back. Built once per version and
//! shared (`Arc`) by every reader.

use std::sync::Arc;

#[cfg(not(target_endian = "little"))]
compile_error!("snapshot blobs are little-endian f32, read in place");

use prost::Message;
use proto::v1;
use tch::{Device, Kind, Tensor, nn};

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("snapshot: {0}")]
    Corrupt(String),
    #[error("snapshot: variable {0} is missing")]
    Missing(String),
    #[error("snapshot: variable {name} has shape {got:?}, the model {want:?}")]
    Shape {
        name: String,
        got: Vec<i64>,
        want: Vec<i64>,
    },
}

#[derive(Debug, Clone)]
pub struct Snapshot {
    pub version: u64,
    pub blob: Arc<Vec<u8>>,
}

impl Snapshot {
    /// The variables of `vs` (sorted by name) at `version`.
    pub fn of(vs: &nn::VarStore, version: u64) -> Snapshot {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Snapshot::of_variables(&vars, version)
    }

    /// Named tensors at `version`. Each tensor's values are copied once, straight into
    /// the blob.
    pub fn of_variables(vars: &[(String, Tensor)], version: u64) -> Snapshot {
        Snapshot::of_variables_in(vars, version, Vec::new())
    }

    /// As [`Snapshot::of_variables`], written into `buffer` (an earlier blob whose memory
    /// is already mapped: a fresh 50 MB allocation costs more in page faults than the copy).
    pub fn of_variables_in(vars: &[(String, Tensor)], version: u64, buffer: Vec<u8>) -> Snapshot {
        let mut header = v1::SnapshotHeader {
            version,
            dtype: "f32".into(),
            tensors: Vec::with_capacity(vars.len()),
        };
        let mut offset = 0u64;
        let mut flats: Vec<Tensor> = Vec::with_capacity(vars.len());
        for (name, t) in vars {
            let flat = t
                .detach()
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .contiguous()
                .view([-1]);
            header.tensors.push(v1::TensorInfo {
                name: name.clone(),
                shape: t.size(),
                offset,
            });
            offset += 4 * flat.numel() as u64;
            flats.push(flat);
        }
        let head = header.encode_to_vec();
        let start = 4 + head.len();
        let mut blob = buffer;
        // Every byte is written below; only a change of length needs a resize.
        if blob.len() != start + offset as usize {
            blob.clear();
            blob.resize(start + offset as usize, 0);
        }
        blob[..4].copy_from_slice(&(head.len() as u32).to_le_bytes());
        blob[4..start].copy_from_slice(&head);
        for (flat, info) in flats.iter().zip(&header.tensors) {
            let at = start + info.offset as usize;
            let n = flat.numel();
            flat.copy_data_u8(&mut blob[at..at + 4 * n], n);
        }
        Snapshot {
            version,
            blob: Arc::new(blob),
        }
    }

    /// A blob received whole; checked when loaded.
    pub fn from_blob(blob: Vec<u8>) -> Result<Snapshot, SnapshotError> {
        let (header, _) = parse(&blob)?;
        Ok(Snapshot {
            version: header.version,
            blob: Arc::new(blob),
        })
    }

    pub fn len(&self) -> usize {
        self.blob.len()
    }

    pub fn is_empty(&self) -> bool {
        self.blob.is_empty()
    }

    /// The blob, borrowed.
    pub fn view(&self) -> SnapshotView<'_> {
        SnapshotView {
            version: self.version,
            bytes: &self.blob,
        }
    }

    /// Copies the snapshot into the variables of `vs`: every variable must be there with
    /// its shape.
    pub fn load_into(&self, vs: &nn::VarStore) -> Result<(), SnapshotError> {
        self.view().load_into(vs)
    }
}

/// A snapshot's blob where it lies — in a [`Snapshot`] or, over iceoryx2, in the shared
/// memory sample itself (read without a copy).
#[derive(Debug, Clone, Copy)]
pub struct SnapshotView<'a> {
    pub version: u64,
    pub bytes: &'a [u8],
}

impl<'a> SnapshotView<'a> {
    /// A blob received whole, checked.
    pub fn parse(bytes: &'a [u8]) -> Result<SnapshotView<'a>, SnapshotError> {
        let (header, _) = parse(bytes)?;
        Ok(SnapshotView {
            version: header.version,
            bytes,
        })
    }

    pub fn len(&self) -> usize {
        self.bytes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// Copies the values into the variables of `vs`: every variable must be there with
    /// its shape. Each tensor is read straight from the blob.
    pub fn load_into(&self, vs: &nn::VarStore) -> Result<(), SnapshotError> {
        let (header, data) = parse(self.bytes)?;
        let vars = vs.variables();
        let device = vs.device();
        for info in &header.tensors {
            let Some(var) = vars.get(&info.name) else {
                continue;
            };
            if var.size() != info.shape {
                return Err(SnapshotError::Shape {
                    name: info.name.clone(),
                    got: info.shape.clone(),
                    want: var.size(),
                });
            }
        }
        for (name, var) in &vars {
            let info = header
                .tensors
                .iter()
                .find(|i| &i.name == name)
                .ok_or_else(|| SnapshotError::Missing(name.clone()))?;
            let count: i64 = info.shape.iter().product();
            let start = info.offset as usize;
            let end = start + 4 * count as usize;
            let bytes = data
                .get(start..end)
                .ok_or_else(|| SnapshotError::Corrupt(format!("{name}: values past the end")))?;
            // The blob is little-endian f32, as libtorch holds it on every platform we build for.
            let src = Tensor::from_data_size(bytes, info.shape.as_slice(), Kind::Float).to_device(device);
            tch::no_grad(|| {
                let mut var = var.shallow_clone();
                var.copy_(&src);
            });
        }
        Ok(())
    }
}

fn parse(blob: &[u8]) -> Result<(v1::SnapshotHeader, &[u8]), SnapshotError> {
    let len = blob
        .get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .ok_or_else(|| SnapshotError::Corrupt("shorter than its header length".into()))?;
    let head = blob
        .get(4..4 + len)
        .ok_or_else(|| SnapshotError::Corrupt("shorter than its header".into()))?;
    let header =
        v1::SnapshotHeader::decode(head).map_err(|e| SnapshotError::Corrupt(format!("header: {e}")))?;
    if header.dtype != "f32" {
        return Err(SnapshotError::Corrupt(format!(
            "dtype {} (only f32 is known)",
            header.dtype
        )));
    }
    Ok((header, &blob[4 + len..]))
}
