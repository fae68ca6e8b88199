//! ONNX files, natively: reading the float32 initializers of any ONNX model (that is how
//! `skylane backbone import` gets VGG-16's weights without Python), writing ONNX graphs
//! (the fp32 backbone's graph, the INT8 QDQ graph with its int8/uint8/int32 initializers,
//! the calibration graph with extra outputs, and test networks), and reading back which
//! operators a model holds (what ONNX Runtime fused a QDQ graph into).
//!
//! Only the parts of `onnx.proto` that skylane uses are modelled; field numbers are those
//! of onnx.proto3 (ONNX IR version 8).

use crate::error::ModelError;
use crate::proto::{packed_varints, Field, Reader, Writer};

/// ONNX `TensorProto.DataType.FLOAT`.
pub const DTYPE_FLOAT: i64 = 1;
/// ONNX `TensorProto.DataType.UINT8`.
pub const DTYPE_UINT8: i64 = 2;
/// ONNX `TensorProto.DataType.INT8`.
pub const DTYPE_INT8: i64 = 3;
/// ONNX `TensorProto.DataType.INT32`.
pub const DTYPE_INT32: i64 = 6;
/// ONNX `TensorProto.DataType.INT64`.
pub const DTYPE_INT64: i64 = 7;

/// Name of an ONNX data type, for error messages.
fn dtype_name(t: i64) -> String {
    match t {
        1 => "float32".into(),
        2 => "uint8".into(),
        3 => "int8".into(),
        6 => "int32".into(),
        7 => "int64".into(),
        10 => "float16".into(),
        11 => "float64".into(),
        16 => "bfloat16".into(),
        t => format!("onnx dtype {t}"),
    }
}

/// A float32 tensor read from a file: name, shape and data (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// The tensor's name.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub data: Vec<f32>,
}

/// One initializer as found in the file, before its dtype is checked.
struct RawTensor<'a> {
    name: String,
    dims: Vec<i64>,
    dtype: i64,
    raw: Option<&'a [u8]>,
    float_data: Vec<f32>,
    external: bool,
}

fn parse_tensor(buf: &[u8]) -> Result<RawTensor<'_>, ModelError> {
    let mut r = Reader::new(buf, "TensorProto");
    let mut t = RawTensor {
        name: String::new(),
        dims: Vec::new(),
        dtype: 0,
        raw: None,
        float_data: Vec::new(),
        external: false,
    };
    while let Some(f) = r.next_field()? {
        match f {
            Field::Varint(1, v) => t.dims.push(v as i64),
            Field::Len(1, b) => t.dims.extend(
                packed_varints(b, "TensorProto.dims")?
                    .into_iter()
                    .map(|v| v as i64),
            ),
            Field::Varint(2, v) => t.dtype = v as i64,
            Field::Fixed32(4, v) => t.float_data.push(f32::from_bits(v)),
            Field::Len(4, b) => {
                if b.len() % 4 != 0 {
                    return Err(ModelError::Onnx(format!(
                        "tensor `{}`: float_data of {} bytes",
                        t.name,
                        b.len()
                    )));
                }
                t.float_data.extend(
                    b.chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                );
            }
            Field::Len(8, b) => {
                t.name = String::from_utf8_lossy(b).into_owned();
            }
            Field::Len(9, b) => t.raw = Some(b),
            Field::Len(13, _) => t.external = true,
            Field::Varint(14, 1) => t.external = true,
            _ => {}
        }
    }
    Ok(t)
}

impl RawTensor<'_> {
    fn into_named(self) -> Result<NamedTensor, ModelError> {
        if self.dtype != DTYPE_FLOAT {
            return Err(ModelError::Dtype {
                name: self.name,
                found: dtype_name(self.dtype),
            });
        }
        if self.external {
            return Err(ModelError::Onnx(format!(
                "tensor `{}` is stored in an external data file, which is not supported",
                self.name
            )));
        }
        let shape: Vec<usize> = self
            .dims
            .iter()
            .map(|&d| usize::try_from(d))
            .collect::<Result<_, _>>()
            .map_err(|_| ModelError::Onnx(format!("tensor `{}`: negative dimension", self.name)))?;
        let count: usize = shape.iter().product();
        let data = match self.raw {
            Some(raw) => {
                if raw.len() != count * 4 {
                    return Err(ModelError::Truncated {
                        name: self.name,
                        found: raw.len(),
                        expected: count * 4,
                    });
                }
                raw.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect()
            }
            None => {
                if self.float_data.len() != count {
                    return Err(ModelError::Truncated {
                        name: self.name,
                        found: self.float_data.len() * 4,
                        expected: count * 4,
                    });
                }
                self.float_data
            }
        };
        Ok(NamedTensor {
            name: self.name,
            shape,
            data,
        })
    }
}

/// Reads the initializers of an ONNX model whose names `want` accepts, as float32 tensors.
///
/// Initializers `want` rejects are skipped without being decoded, so their dtype does not
/// matter. A wanted initializer of another dtype, a truncated body, or a malformed file is an
/// error.
pub fn read_initializers(
    model: &[u8],
    want: impl Fn(&str) -> bool,
) -> Result<Vec<NamedTensor>, ModelError> {
    let mut r = Reader::new(model, "ModelProto");
    let mut graph = None;
    while let Some(f) = r.next_field()? {
        if let Field::Len(7, b) = f {
            graph = Some(b);
        }
    }
    let graph = graph.ok_or_else(|| ModelError::Onnx("file holds no graph".into()))?;
    let mut out = Vec::new();
    let mut g = Reader::new(graph, "GraphProto");
    while let Some(f) = g.next_field()? {
        if let Field::Len(5, b) = f {
            let t = parse_tensor(b)?;
            if want(&t.name) {
                out.push(t.into_named()?);
            }
        } else if f.number() == 5 {
            return Err(ModelError::Onnx("initializer is not a message".into()));
        }
    }
    Ok(out)
}

/// An ONNX node attribute value.
#[derive(Debug, Clone)]
pub enum Attr {
    /// An int64.
    Int(i64),
    /// A float.
    Float(f32),
    /// A list of int64.
    Ints(Vec<i64>),
}

/// One node of a model as read back: its operator and domain (`""` is the default ONNX
/// domain). Enough to see what ONNX Runtime fused a graph into (its optimized model file).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeOp {
    /// Operator type, e.g. `QLinearConv`.
    pub op_type: String,
    /// Operator domain, e.g. `com.microsoft`.
    pub domain: String,
}

/// The nodes of an ONNX model's main graph, in file order.
pub fn read_node_ops(model: &[u8]) -> Result<Vec<NodeOp>, ModelError> {
    let mut r = Reader::new(model, "ModelProto");
    let mut graph = None;
    while let Some(f) = r.next_field()? {
        if let Field::Len(7, b) = f {
            graph = Some(b);
        }
    }
    let graph = graph.ok_or_else(|| ModelError::Onnx("file holds no graph".into()))?;
    let mut out = Vec::new();
    let mut g = Reader::new(graph, "GraphProto");
    while let Some(f) = g.next_field()? {
        if let Field::Len(1, b) = f {
            let mut n = Reader::new(b, "NodeProto");
            let mut op = NodeOp {
                op_type: String::new(),
                domain: String::new(),
            };
            while let Some(nf) = n.next_field()? {
                match nf {
                    Field::Len(4, v) => op.op_type = String::from_utf8_lossy(v).into_owned(),
                    Field::Len(7, v) => op.domain = String::from_utf8_lossy(v).into_owned(),
                    _ => {}
                }
            }
            out.push(op);
        }
    }
    Ok(out)
}

/// Builds an ONNX model: initializers, nodes, one float32 input and float32 outputs.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    nodes: Vec<Writer>,
    initializers: Vec<Writer>,
    counter: usize,
}

fn tensor_proto(name: &str, dims: &[usize], dtype: i64, raw: &[u8]) -> Writer {
    let mut t = Writer::new();
    let dims: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
    t.packed_i64(1, &dims);
    t.varint(2, dtype);
    t.string(8, name);
    t.bytes(9, raw);
    t
}

/// A float32 value's type; `dims` `None`: no shape recorded (ONNX Runtime infers it).
fn value_info(name: &str, dims: Option<&[Option<usize>]>, sym: &str) -> Writer {
    let mut tensor = Writer::new();
    tensor.varint(1, DTYPE_FLOAT);
    if let Some(dims) = dims {
        let mut shape = Writer::new();
        for d in dims {
            let mut dim = Writer::new();
            match d {
                Some(v) => dim.varint(1, *v as i64),
                None => dim.string(2, sym),
            };
            shape.message(1, &dim);
        }
        tensor.message(2, &shape);
    }
    let mut ty = Writer::new();
    ty.message(1, &tensor);
    let mut vi = Writer::new();
    vi.string(1, name);
    vi.message(2, &ty);
    vi
}

impl GraphBuilder {
    /// An empty graph.
    pub fn new() -> Self {
        GraphBuilder::default()
    }

    /// A fresh unique tensor name with the given prefix.
    pub fn fresh(&mut self, prefix: &str) -> String {
        self.counter += 1;
        format!("{prefix}_{}", self.counter)
    }

    /// Adds a float32 initializer.
    pub fn init_f32(&mut self, name: &str, dims: &[usize], data: &[f32]) {
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers
            .push(tensor_proto(name, dims, DTYPE_FLOAT, &raw));
    }

    /// Adds an int64 initializer.
    pub fn init_i64(&mut self, name: &str, dims: &[usize], data: &[i64]) {
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers
            .push(tensor_proto(name, dims, DTYPE_INT64, &raw));
    }

    /// Adds an int32 initializer (e.g. a quantized bias).
    pub fn init_i32(&mut self, name: &str, dims: &[usize], data: &[i32]) {
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers
            .push(tensor_proto(name, dims, DTYPE_INT32, &raw));
    }

    /// Adds an int8 initializer (e.g. quantized weights or a signed zero point).
    pub fn init_i8(&mut self, name: &str, dims: &[usize], data: &[i8]) {
        let raw: Vec<u8> = data.iter().map(|&v| v as u8).collect();
        self.initializers
            .push(tensor_proto(name, dims, DTYPE_INT8, &raw));
    }

    /// Adds a uint8 initializer (e.g. an unsigned zero point).
    pub fn init_u8(&mut self, name: &str, dims: &[usize], data: &[u8]) {
        self.initializers
            .push(tensor_proto(name, dims, DTYPE_UINT8, data));
    }

    /// Adds a node `op(inputs) -> outputs` with attributes.
    pub fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: &[(&str, Attr)]) {
        let mut n = Writer::new();
        for i in inputs {
            n.string(1, i);
        }
        for o in outputs {
            n.string(2, o);
        }
        let name = self.fresh(op);
        n.string(3, &name);
        n.string(4, op);
        for (aname, a) in attrs {
            let mut w = Writer::new();
            w.string(1, aname);
            match a {
                Attr::Float(v) => {
                    w.float(2, *v);
                    w.varint(20, 1);
                }
                Attr::Int(v) => {
                    w.varint(3, *v);
                    w.varint(20, 2);
                }
                Attr::Ints(vs) => {
                    w.packed_i64(8, vs);
                    w.varint(20, 7);
                }
            }
            n.message(5, &w);
        }
        self.nodes.push(n);
    }

    /// Encodes the model (IR version 8, default opset 17). Dimensions given as `None` are
    /// symbolic (the batch).
    pub fn finish(
        self,
        input: (&str, &[Option<usize>]),
        output: (&str, &[Option<usize>]),
    ) -> Vec<u8> {
        self.finish_outputs(input, &[(output.0, Some(output.1))])
    }

    /// As [`Self::finish`], with several float32 outputs; an output's shape `None` is left
    /// for ONNX Runtime to infer (intermediate tensors exposed for calibration).
    pub fn finish_outputs(
        self,
        input: (&str, &[Option<usize>]),
        outputs: &[(&str, Option<&[Option<usize>]>)],
    ) -> Vec<u8> {
        let mut g = Writer::new();
        for n in &self.nodes {
            g.message(1, n);
        }
        g.string(2, "skylane");
        for t in &self.initializers {
            g.message(5, t);
        }
        g.message(11, &value_info(input.0, Some(input.1), "batch"));
        for (name, dims) in outputs {
            g.message(12, &value_info(name, *dims, "batch"));
        }
        let mut opset = Writer::new();
        opset.string(1, "");
        opset.varint(2, 17);
        let mut m = Writer::new();
        m.varint(1, 8);
        m.string(2, "skylane");
        m.string(3, env!("CARGO_PKG_VERSION"));
        m.message(7, &g);
        m.message(8, &opset);
        m.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn initializers_round_trip_and_filter() {
        let mut g = GraphBuilder::new();
        g.init_f32("a", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        g.init_i64("shape", &[2], &[1, -1]);
        g.init_f32("b", &[1], &[0.5]);
        g.node("Identity", &["x"], &["y"], &[]);
        let bytes = g.finish(("x", &[None, Some(3)]), ("y", &[None, Some(3)]));
        let ts = read_initializers(&bytes, |n| n != "shape").expect("read");
        assert_eq!(ts.len(), 2);
        assert_eq!(ts[0].name, "a");
        assert_eq!(ts[0].shape, vec![2, 3]);
        assert_eq!(ts[0].data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(ts[1].data, vec![0.5]);
        // An int64 tensor asked for as float32 is refused, naming it.
        let e = read_initializers(&bytes, |_| true).expect_err("int64");
        assert!(
            e.to_string().contains("`shape`") && e.to_string().contains("int64"),
            "{e}"
        );
    }

    #[test]
    fn truncated_file_is_refused() {
        let mut g = GraphBuilder::new();
        g.init_f32("a", &[64], &[1.0; 64]);
        let bytes = g.finish(("x", &[Some(1)]), ("y", &[Some(1)]));
        let e = read_initializers(&bytes[..bytes.len() / 2], |_| true).expect_err("cut");
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}
