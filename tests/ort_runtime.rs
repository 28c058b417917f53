//! ONNX Runtime works end to end: the pinned library loads, and a model we
//! write with our own ONNX schema (proto/onnx/onnx.proto, through
//! `air2_onnx`) runs and gives the values computed here independently. This
//! also proves the schema's field numbers, which the trainer's exporter
//! relies on.

use air2::runtime::{SessionOptions, session_from_memory};
use air2_onnx::{Dim, GraphBuilder, attr_float};
use ort::value::Tensor;

/// y = relu(alpha * x @ w + b), x: [batch, 3], w: [3, 4], b: [4].
fn gemm_relu_model(w: &[f32], b: &[f32], alpha: f32) -> Vec<u8> {
    let mut g = GraphBuilder::new("gemm_relu");
    let x = g.input("x", &[Dim::Named("batch"), Dim::Fixed(3)]);
    let wc = g.constant("w", &[3, 4], w);
    let bc = g.constant("b", &[4], b);
    let h = g.op("Gemm", &[&x, &wc, &bc], vec![attr_float("alpha", alpha)]);
    let y = g.relu(&h);
    g.output("y", &y, &[Dim::Named("batch"), Dim::Fixed(4)]);
    g.finish("air2-test", &[("air2.contract", "{\"v\":1}".into())])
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
