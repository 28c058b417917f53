//! Writing ONNX models: a small graph builder over our own schema of the
//! ONNX messages (proto/onnx/onnx.proto).
//!
//! burn cannot export ONNX, and the service runs ONNX Runtime, so the trainer
//! builds its networks' graphs here node by node, with the weights as
//! initializers and the model contract in `metadata_props`. Tests run what
//! this writes through ONNX Runtime and compare with independent math.

use prost::Message;

use air2_core::proto::onnx::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto, attribute_proto::AttributeType, tensor_proto::DataType,
    tensor_shape_proto, type_proto,
};

/// The ONNX opset the builder targets (supported by ONNX Runtime 1.31).
pub const OPSET: i64 = 17;
/// ONNX IR version matching [`OPSET`].
pub const IR_VERSION: i64 = 8;

/// One dimension of a graph input or output.
#[derive(Clone, Debug, PartialEq)]
pub enum Dim {
    Fixed(i64),
    /// A symbolic dimension (the batch).
    Named(&'static str),
}

/// An attribute of a node.
pub fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Int as i32),
        i: Some(v),
        ..Default::default()
    }
}

pub fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Ints as i32),
        ints: v.to_vec(),
        ..Default::default()
    }
}

pub fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Float as i32),
        f: Some(v),
        ..Default::default()
    }
}

fn value_info(name: &str, elem: DataType, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| tensor_shape_proto::Dimension {
            value: Some(match d {
                Dim::Fixed(v) => tensor_shape_proto::dimension::Value::DimValue(*v),
                Dim::Named(n) => tensor_shape_proto::dimension::Value::DimParam((*n).into()),
            }),
            denotation: None,
        })
        .collect();
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: Some(elem as i32),
                shape: Some(TensorShapeProto { dim }),
            })),
            denotation: None,
        }),
        doc_string: None,
    }
}

/// Builds one graph; node outputs get unique generated names.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    name: String,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    counter: usize,
}

impl GraphBuilder {
    pub fn new(name: &str) -> Self {
        Self { name: name.into(), ..Default::default() }
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.counter += 1;
        format!("{hint}_{}", self.counter)
    }

    /// Declares a float32 graph input.
    pub fn input(&mut self, name: &str, dims: &[Dim]) -> String {
        self.inputs.push(value_info(name, DataType::Float, dims));
        name.into()
    }

    /// Declares a float32 graph output, produced by the value `from`.
    pub fn output(&mut self, name: &str, from: &str, dims: &[Dim]) {
        self.op_into("Identity", &[from], name, vec![]);
        self.outputs.push(value_info(name, DataType::Float, dims));
    }

    /// A float32 constant (weights), stored as raw little-endian bytes.
    pub fn constant(&mut self, hint: &str, dims: &[i64], data: &[f32]) -> String {
        debug_assert_eq!(dims.iter().product::<i64>() as usize, data.len(), "{hint}: dims and data disagree");
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            name: Some(name.clone()),
            dims: dims.to_vec(),
            data_type: Some(DataType::Float as i32),
            raw_data: Some(data.iter().flat_map(|v| v.to_le_bytes()).collect()),
            ..Default::default()
        });
        name
    }

    /// An int64 constant (shapes, axes).
    pub fn constant_i64(&mut self, hint: &str, dims: &[i64], data: &[i64]) -> String {
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            name: Some(name.clone()),
            dims: dims.to_vec(),
            data_type: Some(DataType::Int64 as i32),
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name
    }

    /// Adds a node with one output and returns the output's name.
    pub fn op(&mut self, op_type: &str, inputs: &[&str], attributes: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op_type.to_lowercase());
        self.op_into(op_type, inputs, &out, attributes);
        out
    }

    fn op_into(&mut self, op_type: &str, inputs: &[&str], output: &str, attributes: Vec<AttributeProto>) {
        let name = self.fresh(op_type);
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.to_string()],
            name: Some(name),
            op_type: Some(op_type.into()),
            attribute: attributes,
            ..Default::default()
        });
    }

    /// The serialized model, with `metadata` as `metadata_props`.
    pub fn finish(self, producer: &str, metadata: &[(&str, String)]) -> Vec<u8> {
        ModelProto {
            ir_version: Some(IR_VERSION),
            opset_import: vec![OperatorSetIdProto { domain: Some(String::new()), version: Some(OPSET) }],
            producer_name: Some(producer.into()),
            producer_version: Some(env!("CARGO_PKG_VERSION").into()),
            graph: Some(GraphProto {
                name: Some(self.name),
                node: self.nodes,
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
                ..Default::default()
            }),
            metadata_props: metadata
                .iter()
                .map(|(k, v)| StringStringEntryProto { key: Some((*k).into()), value: Some(v.clone()) })
                .collect(),
            ..Default::default()
        }
        .encode_to_vec()
    }

    // Layers, in the shapes burn uses.

    /// 2-D convolution; `weight` is [out, in, kh, kw], `bias` [out].
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        &mut self,
        x: &str,
        weight: &[f32],
        bias: Option<&[f32]>,
        shape: [usize; 4],
        stride: [usize; 2],
        padding: [usize; 2],
        groups: usize,
    ) -> String {
        let w = self.constant("conv_w", &shape.map(|d| d as i64), weight);
        let mut inputs = vec![x.to_string(), w];
        if let Some(b) = bias {
            inputs.push(self.constant("conv_b", &[shape[0] as i64], b));
        }
        let refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        let pads = [padding[0], padding[1], padding[0], padding[1]].map(|p| p as i64);
        self.op(
            "Conv",
            &refs,
            vec![
                attr_ints("kernel_shape", &[shape[2] as i64, shape[3] as i64]),
                attr_ints("strides", &stride.map(|s| s as i64)),
                attr_ints("pads", &pads),
                attr_int("group", groups as i64),
            ],
        )
    }

    /// `x @ weight + bias` with `weight` [in, out] (burn's Linear layout).
    pub fn linear(&mut self, x: &str, weight: &[f32], bias: Option<&[f32]>, d_in: usize, d_out: usize) -> String {
        let w = self.constant("linear_w", &[d_in as i64, d_out as i64], weight);
        let b = match bias {
            Some(b) => self.constant("linear_b", &[d_out as i64], b),
            None => self.constant("linear_b", &[d_out as i64], &vec![0.0; d_out]),
        };
        self.op("Gemm", &[x, &w, &b], vec![])
    }

    pub fn relu(&mut self, x: &str) -> String {
        self.op("Relu", &[x], vec![])
    }

    /// [N, C, H, W] -> [N, C].
    pub fn global_average_pool(&mut self, x: &str) -> String {
        let p = self.op("GlobalAveragePool", &[x], vec![]);
        self.op("Flatten", &[&p], vec![attr_int("axis", 1)])
    }

    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.op("Add", &[a, b], vec![])
    }

    pub fn mul(&mut self, a: &str, b: &str) -> String {
        self.op("Mul", &[a, b], vec![])
    }

    /// Reshape to `shape` (0 keeps a dimension, -1 infers one).
    pub fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.constant_i64("shape", &[shape.len() as i64], shape);
        self.op("Reshape", &[x, &s], vec![])
    }

    pub fn concat(&mut self, xs: &[&str], axis: i64) -> String {
        self.op("Concat", xs, vec![attr_int("axis", axis)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builder_writes_a_decodable_model_with_metadata() {
        let mut g = GraphBuilder::new("t");
        let x = g.input("x", &[Dim::Named("batch"), Dim::Fixed(2)]);
        let y = g.linear(&x, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], Some(&[0.5, 0.5, 0.5]), 2, 3);
        g.output("y", &y, &[Dim::Named("batch"), Dim::Fixed(3)]);
        let bytes = g.finish("test", &[("k", "v".into())]);
        let m = ModelProto::decode(bytes.as_slice()).unwrap();
        assert_eq!(m.metadata_props[0].value.as_deref(), Some("v"));
        let graph = m.graph.unwrap();
        assert_eq!(graph.node.iter().map(|n| n.op_type.clone().unwrap()).collect::<Vec<_>>(), ["Gemm", "Identity"]);
        assert_eq!(graph.initializer[0].raw_data.as_ref().unwrap().len(), 6 * 4);
    }
}
