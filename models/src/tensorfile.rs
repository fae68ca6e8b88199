//! The one safetensors writer: named tensors (any dtype, little-endian bytes) and an
//! optional JSON metadata entry, serialised to deterministic bytes (so their sha256
//! identifies what they hold). The fp32 backbone ([`crate::weights`]), the INT8 backbone
//! ([`crate::int8`]) and model artifacts ([`crate::artifact`]) are written through it.

use crate::error::ModelError;
use safetensors::tensor::{Dtype, TensorView};
use serde::Serialize;
use std::collections::HashMap;

/// One tensor to write: its name, dtype, shape and raw little-endian bytes.
pub type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

/// Serialises `tensors` (in this order) with no metadata.
pub fn to_safetensors(tensors: &[RawTensor]) -> Result<Vec<u8>, ModelError> {
    serialize(tensors, None)
}

/// Serialises `tensors` with `meta` as JSON under the metadata key `key`.
pub fn to_safetensors_with<M: Serialize>(
    tensors: &[RawTensor],
    key: &str,
    meta: &M,
) -> Result<Vec<u8>, ModelError> {
    let meta = serde_json::to_string(meta).map_err(|e| ModelError::Invalid {
        what: "metadata",
        message: e.to_string(),
    })?;
    serialize(tensors, Some(HashMap::from([(key.to_string(), meta)])))
}

fn serialize(
    tensors: &[RawTensor],
    meta: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, ModelError> {
    let views = tensors
        .iter()
        .map(|(n, d, s, b)| {
            TensorView::new(*d, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| ModelError::Invalid {
                    what: "tensor",
                    message: format!("{n}: {e}"),
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, meta).map_err(|e| ModelError::Invalid {
        what: "safetensors",
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::SafeTensors;

    #[test]
    fn written_tensors_and_metadata_read_back_and_the_bytes_are_deterministic() {
        let ts: Vec<RawTensor> = vec![
            (
                "b".into(),
                Dtype::F32,
                vec![2],
                [1.5f32, -2.0]
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            ),
            ("a".into(), Dtype::I8, vec![1, 3], vec![1, 255, 7]),
        ];
        let bytes = to_safetensors_with(&ts, "skylane", &vec!["x"]).expect("write");
        assert_eq!(
            bytes,
            to_safetensors_with(&ts, "skylane", &vec!["x"]).expect("again")
        );
        let (_, meta) = SafeTensors::read_metadata(&bytes).expect("header");
        let md = meta.metadata().as_ref().expect("metadata");
        assert_eq!(md.get("skylane").map(String::as_str), Some("[\"x\"]"));
        let st = SafeTensors::deserialize(&bytes).expect("read");
        let a = st.tensor("a").expect("a");
        assert_eq!(
            (a.dtype(), a.shape(), a.data()),
            (Dtype::I8, &[1usize, 3][..], &[1u8, 255, 7][..])
        );
        assert_eq!(st.tensor("b").expect("b").shape(), &[2]);
        assert!(
            SafeTensors::read_metadata(&to_safetensors(&ts).expect("plain"))
                .expect("h")
                .1
                .metadata()
                .is_none()
        );
        // A shape that does not match the bytes is refused, naming the tensor.
        let bad = vec![("c".to_string(), Dtype::F32, vec![3], vec![0u8; 4])];
        assert!(to_safetensors(&bad)
            .expect_err("bad")
            .to_string()
            .contains('c'));
    }
}
