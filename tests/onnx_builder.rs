//! The ONNX graph builder's layers, run by ONNX Runtime, against the same
//! layers computed here by hand: convolution (weights [out, in, kh, kw],
//! stride, padding), ReLU, global average pooling and a linear layer with
//! burn's [in, out] weight layout.

use air2::runtime::{SessionOptions, session_from_memory};
use air2_onnx::{Dim, GraphBuilder};
use ort::value::Tensor;

fn rand(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect()
}

#[test]
fn conv_relu_pool_linear_match_a_hand_computation() {
    let (n, c, h, w) = (2usize, 3usize, 7usize, 9usize);
    let (oc, k) = (4usize, 3usize);
    let (d_out, stride, pad) = (5usize, 2usize, 1usize);
    let x = rand(n * c * h * w, 1);
    let cw = rand(oc * c * k * k, 2);
    let cb = rand(oc, 3);
    let lw = rand(oc * d_out, 4);
    let lb = rand(d_out, 5);

    let mut g = GraphBuilder::new("probe");
    let input = g.input("x", &[Dim::Named("batch"), Dim::Fixed(c as i64), Dim::Fixed(h as i64), Dim::Fixed(w as i64)]);
    let y = g.conv2d(&input, &cw, Some(&cb), [oc, c, k, k], [stride, stride], [pad, pad], 1);
    let y = g.relu(&y);
    let y = g.global_average_pool(&y);
    let y = g.linear(&y, &lw, Some(&lb), oc, d_out);
    g.output("y", &y, &[Dim::Named("batch"), Dim::Fixed(d_out as i64)]);
    let model = g.finish("test", &[]);

    let mut session = session_from_memory(&model, &SessionOptions::default()).unwrap();
    let outputs = session.run(ort::inputs!["x" => Tensor::from_array(([n, c, h, w], x.clone())).unwrap()]).unwrap();
    let (shape, got) = outputs["y"].try_extract_tensor::<f32>().unwrap();
    assert_eq!(&shape[..], &[n as i64, d_out as i64]);

    // By hand.
    let (oh, ow) = ((h + 2 * pad - k) / stride + 1, (w + 2 * pad - k) / stride + 1);
    for b in 0..n {
        let mut pooled = vec![0f32; oc];
        for o in 0..oc {
            let mut sum = 0f32;
            for i in 0..oh {
                for j in 0..ow {
                    let mut acc = cb[o];
                    for ci in 0..c {
                        for ki in 0..k {
                            for kj in 0..k {
                                let (yi, xj) = (
                                    (i * stride + ki) as isize - pad as isize,
                                    (j * stride + kj) as isize - pad as isize,
                                );
                                if yi < 0 || xj < 0 || yi >= h as isize || xj >= w as isize {
                                    continue;
                                }
                                let xv = x[((b * c + ci) * h + yi as usize) * w + xj as usize];
                                acc += xv * cw[((o * c + ci) * k + ki) * k + kj];
                            }
                        }
                    }
                    sum += acc.max(0.0);
                }
            }
            pooled[o] = sum / (oh * ow) as f32;
        }
        for d in 0..d_out {
            let want: f32 = lb[d] + (0..oc).map(|o| pooled[o] * lw[o * d_out + d]).sum::<f32>();
            let have = got[b * d_out + d];
            assert!((have - want).abs() < 1e-5, "y[{b},{d}] = {have}, want {want}");
        }
    }
}
