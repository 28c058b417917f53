//! ONNX Runtime works end to end: the pinned library loads, and a model we
//! write with our own ONNX schema (proto/onnx/onnx.proto) runs and gives the
//! values computed here independently. This also proves the schema's field
//! numbers, which the trainer's exporter relies on.

use air2::proto::onnx::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto, attribute_proto::AttributeType, tensor_proto::DataType,
    tensor_shape_proto, type_proto,
};
use air2::runtime::{SessionOptions, session_from_memory};
use ort::value::Tensor;
use prost::Message;

fn value_info(name: &str, dims: &[Option<i64>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| tensor_shape_proto::Dimension {
            value: Some(match d {
                Some(v) => tensor_shape_proto::dimension::Value::DimValue(*v),
                None => tensor_shape_proto::dimension::Value::DimParam("batch".into()),
            }),
            denotation: None,
        })
        .collect();
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: Some(DataType::Float as i32),
                shape: Some(TensorShapeProto { dim }),
            })),
            denotation: None,
        }),
        doc_string: None,
    }
}

fn tensor(name: &str, dims: &[i64], data: &[f32]) -> TensorProto {
    TensorProto {
        name: Some(name.into()),
        dims: dims.to_vec(),
        data_type: Some(DataType::Float as i32),
        float_data: data.to_vec(),
        ..Default::default()
    }
}

/// y = relu(alpha * x @ w + b), x: [batch, 3], w: [3, 4], b: [4].
fn gemm_relu_model(w: &[f32], b: &[f32], alpha: f32) -> Vec<u8> {
    let gemm = NodeProto {
        input: vec!["x".into(), "w".into(), "b".into()],
        output: vec!["h".into()],
        name: Some("gemm".into()),
        op_type: Some("Gemm".into()),
        attribute: vec![AttributeProto {
            name: Some("alpha".into()),
            r#type: Some(AttributeType::Float as i32),
            f: Some(alpha),
            ..Default::default()
        }],
        ..Default::default()
    };
    let relu = NodeProto {
        input: vec!["h".into()],
        output: vec!["y".into()],
        name: Some("relu".into()),
        op_type: Some("Relu".into()),
        ..Default::default()
    };
    ModelProto {
        ir_version: Some(8),
        opset_import: vec![OperatorSetIdProto { domain: Some(String::new()), version: Some(17) }],
        producer_name: Some("air2-test".into()),
        graph: Some(GraphProto {
            name: Some("gemm_relu".into()),
            node: vec![gemm, relu],
            initializer: vec![tensor("w", &[3, 4], w), tensor("b", &[4], b)],
            input: vec![value_info("x", &[None, Some(3)])],
            output: vec![value_info("y", &[None, Some(4)])],
            ..Default::default()
        }),
        metadata_props: vec![StringStringEntryProto {
            key: Some("air2.contract".into()),
            value: Some("{\"v\":1}".into()),
        }],
        ..Default::default()
    }
    .encode_to_vec()
}

#[test]
fn onnx_runtime_runs_a_model_we_wrote() {
    let w: Vec<f32> = (0..12).map(|i| (i as f32 - 5.5) * 0.25).collect();
    let b = [0.5f32, -1.0, 0.0, 2.0];
    let alpha = 1.5f32;
    let x: Vec<f32> = vec![1.0, -2.0, 0.5, 3.0, 0.25, -1.0];
    let model = gemm_relu_model(&w, &b, alpha);

    let mut session = session_from_memory(&model, &SessionOptions::default()).expect("ONNX Runtime loads our model");
    let meta = session.metadata().unwrap();
    assert_eq!(meta.custom("air2.contract").as_deref(), Some("{\"v\":1}"), "metadata travels in the model");
    drop(meta);

    let input = Tensor::from_array(([2usize, 3], x.clone())).unwrap();
    let outputs = session.run(ort::inputs!["x" => input]).unwrap();
    let (shape, y) = outputs["y"].try_extract_tensor::<f32>().unwrap();
    assert_eq!(&shape[..], &[2, 4]);

    // The same function, computed here.
    for r in 0..2 {
        for c in 0..4 {
            let dot: f32 = (0..3).map(|k| x[r * 3 + k] * w[k * 4 + c]).sum();
            let want = (alpha * dot + b[c]).max(0.0);
            let got = y[r * 4 + c];
            assert!((got - want).abs() < 1e-5, "y[{r},{c}] = {got}, want {want}");
        }
    }
    assert!(y.contains(&0.0) && y.iter().any(|&v| v > 0.0), "the test data exercises both sides of the relu");
}

#[test]
fn a_broken_model_is_an_error_not_a_panic() {
    let err = session_from_memory(b"not an onnx model", &SessionOptions::default()).unwrap_err();
    assert!(err.to_string().contains("ONNX Runtime"), "{err}");
}
