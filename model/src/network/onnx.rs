//! The network as an ONNX graph (opset 17), written from the weights by hand.
//!
//! Why by hand: burn-onnx 0.22's exporter has no LeakyRelu, LayerNorm, sin/cos or max over
//! points, which this network needs. The graph mirrors `layers.rs` op for op, so running it
//! in onnxruntime is an independent check of our burn kernels (the test
//! `model/tests/onnx_reference.rs`), and the file lets users run the network elsewhere.
//!
//! Inputs: `image` `[batch, 3, image_px, image_px]` in [0, 1], `dsm` `[batch, points, 3]`
//! and `queries` `[batch, queries, 3]` in the unit cube. Outputs: `coarse` and `logits`
//! `[batch, queries]`, `colours` `[batch, queries, 3]` — the fields of `NetworkOutput`.
//! A locally conditioned network also takes `heights` `[batch, queries, 4]` (height-aligned
//! features; 11 with the height context) and `taps` `[batch, queries · 4]` (int64) with `tap_weights`
//! `[batch, queries, 4]` (pixel-aligned features), computed outside the graph as
//! `crate::local` does. Dropout is the identity at inference and has no node.

use burn::nn::conv::{Conv1d, Conv2d};
use burn::nn::{BatchNorm, LayerNorm, Linear, PaddingConfig1d, PaddingConfig2d};
use burn::prelude::*;
use prost::Message;
use thiserror::Error;

use super::ModelConfig;
use super::layers::{
    BasicBlock, DecoderLayer, DsmEncoder, FOURIER_ANCHOR, ImageEncoder, L2_FLOOR,
    LAYER_NORM_EPSILON, Network, fourier_factor,
};

/// The generated ONNX protobuf types (`model/proto/onnx.proto`, see `build.rs`).
#[allow(clippy::all, missing_docs)]
pub mod proto {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

use proto::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto, attribute_proto::AttributeType,
    tensor_proto::DataType, tensor_shape_proto::Dimension, tensor_shape_proto::dimension,
    type_proto,
};

/// The ONNX operator set the graph uses (LayerNormalization needs 17).
pub const OPSET: i64 = 17;
/// ONNX IR version 8 (the one that goes with opset 17).
const IR_VERSION: i64 = 8;

/// Why a network could not be exported.
#[derive(Debug, Error)]
pub enum OnnxError {
    #[error("ONNX export: {0} has no ONNX equivalent in this exporter")]
    Unsupported(String),
    #[error("ONNX export: reading tensor {name}: {problem}")]
    Tensor { name: String, problem: String },
}

/// The network `net` of shape `config` as a serialised ONNX `ModelProto`.
pub fn export_onnx(net: &Network, config: &ModelConfig) -> Result<Vec<u8>, OnnxError> {
    Ok(onnx_model(net, config)?.encode_to_vec())
}

/// The network as an ONNX `ModelProto` (for callers that inspect it before writing).
pub fn onnx_model(net: &Network, config: &ModelConfig) -> Result<ModelProto, OnnxError> {
    let mut g = Builder::default();
    let latent_dsm = g.dsm_encoder(&net.dsm, "dsm")?;
    let (latent_img, pixels) = g.image_encoder(&net.image, "image", net.pixel_features)?;
    let latent = g.node("Concat", &[&latent_dsm, &latent_img], vec![int("axis", 1)]);
    let (coarse, logits, colours) = g.decoder(net, &latent, pixels.as_deref(), "queries")?;
    g.rename(&coarse, "coarse");
    g.rename(&logits, "logits");
    g.rename(&colours, "colours");

    let px = config.image_px as i64;
    let graph = GraphProto {
        name: Some("treeon".into()),
        node: g.nodes,
        initializer: g.initializers,
        input: vec![
            value_info(
                "image",
                &[Dim::P("batch"), Dim::V(3), Dim::V(px), Dim::V(px)],
            ),
            value_info("dsm", &[Dim::P("batch"), Dim::P("points"), Dim::V(3)]),
            value_info("queries", &[Dim::P("batch"), Dim::P("queries"), Dim::V(3)]),
        ]
        .into_iter()
        .chain(net.height_features.then(|| {
            value_info(
                "heights",
                &[
                    Dim::P("batch"),
                    Dim::P("queries"),
                    Dim::V(net.height_dims as i64),
                ],
            )
        }))
        .chain(
            net.pixel_features
                .then(|| {
                    [
                        int64_value_info("taps", &[Dim::P("batch"), Dim::P("taps")]),
                        value_info(
                            "tap_weights",
                            &[Dim::P("batch"), Dim::P("queries"), Dim::V(4)],
                        ),
                    ]
                })
                .into_iter()
                .flatten(),
        )
        .collect(),
        output: vec![
            value_info("coarse", &[Dim::P("batch"), Dim::P("queries")]),
            value_info("logits", &[Dim::P("batch"), Dim::P("queries")]),
            value_info("colours", &[Dim::P("batch"), Dim::P("queries"), Dim::V(3)]),
        ],
        doc_string: Some(format!(
            "TreeON occupancy and colour network; config {}",
            serde_json::to_string(config).unwrap_or_default()
        )),
        ..Default::default()
    };
    Ok(ModelProto {
        ir_version: Some(IR_VERSION),
        opset_import: vec![OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(OPSET),
        }],
        producer_name: Some("treeon".into()),
        producer_version: Some(env!("CARGO_PKG_VERSION").into()),
        graph: Some(graph),
        ..Default::default()
    })
}

enum Dim {
    V(i64),
    P(&'static str),
}

fn int64_value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let mut v = value_info(name, dims);
    if let Some(type_proto::Value::TensorType(t)) = v.r#type.as_mut().and_then(|t| t.value.as_mut())
    {
        t.elem_type = Some(DataType::Int64 as i32);
    }
    v
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Dim::V(v) => dimension::Value::DimValue(*v),
                Dim::P(p) => dimension::Value::DimParam((*p).into()),
            }),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: Some(DataType::Float as i32),
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Int as i32),
        i: Some(v),
        ..Default::default()
    }
}

fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Ints as i32),
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn float(name: &str, v: f64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Float as i32),
        f: Some(v as f32),
        ..Default::default()
    }
}

/// Accumulates nodes and initialisers with unique value names.
#[derive(Default)]
struct Builder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    next: usize,
}

impl Builder {
    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    /// One node with one output; returns the output's name.
    fn node(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name: Some(out.clone()),
            op_type: Some(op.into()),
            attribute,
            ..Default::default()
        });
        out
    }

    /// Renames the value `from` (the output of the last node that wrote it) to `to`.
    fn rename(&mut self, from: &str, to: &str) {
        for n in &mut self.nodes {
            for o in &mut n.output {
                if o == from {
                    *o = to.into();
                }
            }
            for i in &mut n.input {
                if i == from {
                    *i = to.into();
                }
            }
        }
    }

    fn f32_tensor(&mut self, hint: &str, dims: &[usize], values: Vec<f32>) -> String {
        let name = self.fresh(hint);
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: Some(DataType::Float as i32),
            name: Some(name.clone()),
            raw_data: Some(raw),
            ..Default::default()
        });
        name
    }

    fn i64_tensor(&mut self, hint: &str, values: &[i64]) -> String {
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            dims: vec![values.len() as i64],
            data_type: Some(DataType::Int64 as i32),
            name: Some(name.clone()),
            int64_data: values.to_vec(),
            ..Default::default()
        });
        name
    }

    fn scalar(&mut self, v: f32) -> String {
        self.f32_tensor("const", &[], vec![v])
    }

    fn weight<const D: usize>(&mut self, hint: &str, t: Tensor<D>) -> Result<String, OnnxError> {
        let dims = t.dims().to_vec();
        let values = t
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| OnnxError::Tensor {
                name: hint.into(),
                problem: format!("{e:?}"),
            })?;
        Ok(self.f32_tensor(hint, &dims, values))
    }

    /// `x · W + b` for `x` of any rank ≥ 2 (burn's Linear keeps W as `[in, out]`).
    fn linear(&mut self, l: &Linear, x: &str) -> Result<String, OnnxError> {
        let w = self.weight("linear_w", l.weight.val())?;
        let y = self.node("MatMul", &[x, &w], vec![]);
        match &l.bias {
            Some(b) => {
                let b = self.weight("linear_b", b.val())?;
                Ok(self.node("Add", &[&y, &b], vec![]))
            }
            None => Ok(y),
        }
    }

    /// BatchNormalization with the running statistics; `[B, C]` inputs go through an
    /// `[B, C, 1]` view, the rank every runtime accepts.
    fn batch_norm(&mut self, bn: &BatchNorm, x: &str, rank2: bool) -> Result<String, OnnxError> {
        let scale = self.weight("bn_scale", bn.gamma.val())?;
        let bias = self.weight("bn_bias", bn.beta.val())?;
        let mean = self.weight("bn_mean", bn.running_mean.value())?;
        let var = self.weight("bn_var", bn.running_var.value())?;
        let attrs = vec![float("epsilon", bn.epsilon)];
        if rank2 {
            let axes = self.i64_tensor("axes", &[2]);
            let x3 = self.node("Unsqueeze", &[x, &axes], vec![]);
            let y = self.node(
                "BatchNormalization",
                &[&x3, &scale, &bias, &mean, &var],
                attrs,
            );
            Ok(self.node("Squeeze", &[&y, &axes], vec![]))
        } else {
            Ok(self.node(
                "BatchNormalization",
                &[x, &scale, &bias, &mean, &var],
                attrs,
            ))
        }
    }

    fn layer_norm(&mut self, ln: &LayerNorm, x: &str) -> Result<String, OnnxError> {
        let scale = self.weight("ln_scale", ln.gamma.val())?;
        let mut inputs = vec![x.to_string(), scale];
        if let Some(b) = &ln.beta {
            inputs.push(self.weight("ln_bias", b.val())?);
        }
        let refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        Ok(self.node(
            "LayerNormalization",
            &refs,
            vec![int("axis", -1), float("epsilon", LAYER_NORM_EPSILON)],
        ))
    }

    fn leaky(&mut self, x: &str, slope: f64) -> String {
        self.node("LeakyRelu", &[x], vec![float("alpha", slope)])
    }

    fn conv2d(&mut self, c: &Conv2d, x: &str) -> Result<String, OnnxError> {
        let pads = match &c.padding {
            PaddingConfig2d::Valid => vec![0, 0, 0, 0],
            // ONNX pads are (x1_begin, x2_begin, x1_end, x2_end) = burn's (t, l, b, r).
            PaddingConfig2d::Explicit(t, l, b, r) => vec![*t, *l, *b, *r],
            PaddingConfig2d::Same => return Err(OnnxError::Unsupported("'same' padding".into())),
        };
        let b = c.bias.as_ref().map(|b| b.val());
        self.conv(
            x,
            c.weight.val(),
            b,
            &c.kernel_size,
            &c.stride,
            &c.dilation,
            &pads,
            c.groups,
        )
    }

    fn conv1d(&mut self, c: &Conv1d, x: &str) -> Result<String, OnnxError> {
        let pads = match &c.padding {
            PaddingConfig1d::Valid => vec![0, 0],
            PaddingConfig1d::Explicit(l, r) => vec![*l, *r],
            PaddingConfig1d::Same => return Err(OnnxError::Unsupported("'same' padding".into())),
        };
        let b = c.bias.as_ref().map(|b| b.val());
        self.conv(
            x,
            c.weight.val(),
            b,
            &[c.kernel_size],
            &[c.stride],
            &[c.dilation],
            &pads,
            c.groups,
        )
    }

    /// One Conv node of any rank.
    #[allow(clippy::too_many_arguments)]
    fn conv<const D: usize>(
        &mut self,
        x: &str,
        weight: Tensor<D>,
        bias: Option<Tensor<1>>,
        kernel: &[usize],
        strides: &[usize],
        dilations: &[usize],
        pads: &[usize],
        groups: usize,
    ) -> Result<String, OnnxError> {
        let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<i64>>();
        let w = self.weight("conv_w", weight)?;
        let mut inputs = vec![x.to_string(), w];
        if let Some(b) = bias {
            inputs.push(self.weight("conv_b", b)?);
        }
        let refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        Ok(self.node(
            "Conv",
            &refs,
            vec![
                ints("kernel_shape", &as_i64(kernel)),
                ints("strides", &as_i64(strides)),
                ints("dilations", &as_i64(dilations)),
                ints("pads", &as_i64(pads)),
                int("group", groups as i64),
            ],
        ))
    }

    /// `x / √max(Σx², floor²)` over axis 1, as `layers::l2_normalize`.
    fn l2_normalize(&mut self, x: &str) -> String {
        let sq = self.node("Mul", &[x, x], vec![]);
        let axes = self.i64_tensor("axes", &[1]);
        let sum = self.node("ReduceSum", &[&sq, &axes], vec![int("keepdims", 1)]);
        let floor = self.scalar((L2_FLOOR * L2_FLOOR) as f32);
        let sum = self.node("Max", &[&sum, &floor], vec![]);
        let norm = self.node("Sqrt", &[&sum], vec![]);
        self.node("Div", &[x, &norm], vec![])
    }

    fn block(&mut self, b: &BasicBlock, x: &str) -> Result<String, OnnxError> {
        let y = self.conv2d(&b.conv1, x)?;
        let y = self.batch_norm(&b.bn1, &y, false)?;
        let y = self.node("Relu", &[&y], vec![]);
        let y = self.conv2d(&b.conv2, &y)?;
        let y = self.batch_norm(&b.bn2, &y, false)?;
        let s = match &b.down {
            Some((c, n)) => {
                let s = self.conv2d(c, x)?;
                self.batch_norm(n, &s, false)?
            }
            None => x.to_string(),
        };
        let sum = self.node("Add", &[&y, &s], vec![]);
        Ok(self.node("Relu", &[&sum], vec![]))
    }

    /// The image latent and, with `pixels`, the flattened pixel map (`layers::pixel_map`).
    fn image_encoder(
        &mut self,
        e: &ImageEncoder,
        input: &str,
        pixels: bool,
    ) -> Result<(String, Option<String>), OnnxError> {
        let x = self.conv2d(&e.stem, input)?;
        let x = self.batch_norm(&e.stem_bn, &x, false)?;
        let x = self.node("Relu", &[&x], vec![]);
        let pads = match &e.pool.padding {
            PaddingConfig2d::Valid => [0, 0, 0, 0],
            PaddingConfig2d::Explicit(t, l, b, r) => [*t, *l, *b, *r].map(|v| v as i64),
            PaddingConfig2d::Same => return Err(OnnxError::Unsupported("'same' pooling".into())),
        };
        let mut x = self.node(
            "MaxPool",
            &[&x],
            vec![
                ints("kernel_shape", &e.pool.kernel_size.map(|v| v as i64)),
                ints("strides", &e.pool.stride.map(|v| v as i64)),
                ints("pads", &pads),
            ],
        );
        let mut map = None;
        for (i, b) in e.blocks.iter().enumerate() {
            x = self.block(b, &x)?;
            if pixels && i == 1 {
                map = Some(self.pixel_map(&x, input, b.conv2.weight.dims()[0]));
            }
        }
        // AdaptiveAvgPool2d to 1 × 1, flattened.
        let x = self.node("GlobalAveragePool", &[&x], vec![]);
        let x = self.node("Flatten", &[&x], vec![int("axis", 1)]);
        let x = self.linear(&e.head1, &x)?;
        let x = self.batch_norm(&e.head_bn, &x, true)?;
        let x = self.leaky(&x, e.slope);
        let x = self.linear(&e.head2, &x)?;
        Ok((self.l2_normalize(&x), map))
    }

    /// `layers::pixel_map`: the `[B, C, S, S]` features beside the image averaged over 4 × 4
    /// blocks, as `[B, C + 3, S²]`.
    fn pixel_map(&mut self, features: &str, image: &str, channels: usize) -> String {
        let rgb = self.node(
            "AveragePool",
            &[image],
            vec![ints("kernel_shape", &[4, 4]), ints("strides", &[4, 4])],
        );
        let both = self.node("Concat", &[features, &rgb], vec![int("axis", 1)]);
        let shape = self.i64_tensor("shape", &[0, channels as i64 + 3, -1]);
        self.node("Reshape", &[&both, &shape], vec![])
    }

    /// `layers::sample_taps`: the map `[B, C, S²]` at the taps, as `[B, N, C]`.
    fn sample_taps(&mut self, map: &str, channels: usize) -> String {
        let axes = self.i64_tensor("axes", &[1]);
        let idx = self.node("Unsqueeze", &["taps", &axes], vec![]);
        let shape = self.i64_tensor("shape", &[1, channels as i64, 1]);
        let idx = self.node("Expand", &[&idx, &shape], vec![]);
        let picked = self.node("GatherElements", &[map, &idx], vec![int("axis", 2)]);
        let shape = self.i64_tensor("shape", &[0, 0, -1, 4]);
        let picked = self.node("Reshape", &[&picked, &shape], vec![]);
        let w = self.node("Unsqueeze", &["tap_weights", &axes], vec![]);
        let weighted = self.node("Mul", &[&picked, &w], vec![]);
        let axes3 = self.i64_tensor("axes", &[3]);
        let sampled = self.node("ReduceSum", &[&weighted, &axes3], vec![int("keepdims", 0)]);
        self.node("Transpose", &[&sampled], vec![ints("perm", &[0, 2, 1])])
    }

    fn dsm_encoder(&mut self, e: &DsmEncoder, input: &str) -> Result<String, OnnxError> {
        let mut x = self.node("Transpose", &[input], vec![ints("perm", &[0, 2, 1])]);
        let last = e.convs.len() - 1;
        for (i, (c, n)) in e.convs.iter().zip(&e.norms).enumerate() {
            x = self.conv1d(c, &x)?;
            x = self.batch_norm(n, &x, false)?;
            if i < last {
                x = self.leaky(&x, e.slope);
            }
        }
        // Max over points (opset 17: axes is an attribute of ReduceMax).
        let x = self.node(
            "ReduceMax",
            &[&x],
            vec![ints("axes", &[2]), int("keepdims", 0)],
        );
        Ok(self.l2_normalize(&x))
    }

    /// `[x', sin(2^k π x'), cos(2^k π x')]`, x' = 2(q − 0.5), as `layers::fourier_encode`:
    /// the sine and cosine every `FOURIER_ANCHOR` bands, the angle doubled in between.
    fn fourier(&mut self, q: &str, bands: usize) -> String {
        let half = self.scalar(0.5);
        let two = self.scalar(2.0);
        let minus_two = self.scalar(-2.0);
        let one = self.scalar(1.0);
        let centred = self.node("Sub", &[q, &half], vec![]);
        let x = self.node("Mul", &[&centred, &two], vec![]);
        let mut parts = vec![x.clone()];
        let mut wave: Option<(String, String)> = None;
        for k in 0..bands {
            let (sin, cos) = match wave.filter(|_| k % FOURIER_ANCHOR != 0) {
                Some((sin, cos)) => {
                    // sin 2a = (sin a · cos a) · 2, cos 2a = (sin a · sin a) · −2 + 1.
                    let sc = self.node("Mul", &[&sin, &cos], vec![]);
                    let ss = self.node("Mul", &[&sin, &sin], vec![]);
                    let scaled = self.node("Mul", &[&ss, &minus_two], vec![]);
                    (
                        self.node("Mul", &[&sc, &two], vec![]),
                        self.node("Add", &[&scaled, &one], vec![]),
                    )
                }
                None => {
                    // The same f32 factor burn multiplies by.
                    let f = self.scalar(fourier_factor(k) as f32);
                    let a = self.node("Mul", &[&x, &f], vec![]);
                    (
                        self.node("Sin", &[&a], vec![]),
                        self.node("Cos", &[&a], vec![]),
                    )
                }
            };
            parts.push(sin.clone());
            parts.push(cos.clone());
            wave = Some((sin, cos));
        }
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        self.node("Concat", &refs, vec![int("axis", 2)])
    }

    fn decoder_layer(
        &mut self,
        l: &DecoderLayer,
        x: &str,
        latent: &str,
        slope: f64,
    ) -> Result<String, OnnxError> {
        let z = self.linear(&l.latent, latent)?;
        let axes = self.i64_tensor("axes", &[1]);
        let z = self.node("Unsqueeze", &[&z, &axes], vec![]);
        let h = self.linear(&l.features, x)?;
        let h = self.node("Add", &[&h, &z], vec![]);
        let h = self.layer_norm(&l.norm, &h)?;
        let h = self.leaky(&h, slope);
        Ok(if l.residual {
            self.node("Add", &[&h, x], vec![])
        } else {
            h
        })
    }

    /// Returns (coarse, logits, colours).
    fn decoder(
        &mut self,
        net: &Network,
        latent: &str,
        pixels: Option<&str>,
        queries: &str,
    ) -> Result<(String, String, String), OnnxError> {
        let mut parts = vec![self.fourier(queries, net.bands)];
        if net.height_features {
            parts.push("heights".to_string());
        }
        if let Some(map) = pixels {
            let channels = net.image.blocks[1].conv2.weight.dims()[0] + 3;
            parts.push(self.sample_taps(map, channels));
        }
        let pe = if parts.len() == 1 {
            parts.remove(0)
        } else {
            let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
            self.node("Concat", &refs, vec![int("axis", 2)])
        };
        let mut x = pe.clone();
        for l in &net.layers {
            x = self.decoder_layer(l, &x, latent, net.slope)?;
        }
        let axes = self.i64_tensor("axes", &[2]);
        let occ = self.linear(&net.occupancy, &x)?;
        let coarse = self.node("Squeeze", &[&occ, &axes], vec![]);
        let xc = self.node("Concat", &[&x, &pe], vec![int("axis", 2)]);
        let mut rgb = self.linear(&net.colour, &xc)?;
        if let Some(m) = &net.colour_mlp {
            // The hidden layer reads the features and the local inputs, not the Fourier part.
            let local: Vec<&str> = std::iter::once(x.as_str())
                .chain(parts.iter().skip(1).map(String::as_str))
                .collect();
            let input = if local.len() == 1 {
                x.clone()
            } else {
                self.node("Concat", &local, vec![int("axis", 2)])
            };
            let h = self.linear(&m.hidden, &input)?;
            let h = self.leaky(&h, net.slope);
            let extra = self.linear(&m.out, &h)?;
            rgb = self.node("Add", &[&rgb, &extra], vec![]);
        }
        let colours = self.node("Sigmoid", &[&rgb], vec![]);
        let mut r = x;
        for (lin, norm) in &net.refine {
            let h = self.linear(lin, &r)?;
            let h = self.layer_norm(norm, &h)?;
            r = self.leaky(&h, net.slope);
        }
        let delta = self.linear(&net.refine_out, &r)?;
        let delta = self.node("Squeeze", &[&delta, &axes], vec![]);
        let logits = self.node("Add", &[&coarse, &delta], vec![]);
        Ok((coarse, logits, colours))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn graph_is_well_formed() {
        let c = ModelConfig::tiny();
        let net = Network::new(&c, &Device::flex());
        let m = onnx_model(&net, &c).unwrap();
        let g = m.graph.as_ref().unwrap();
        // Every node input is a graph input, an initialiser or an earlier node's output.
        let mut known: std::collections::HashSet<String> = g
            .input
            .iter()
            .map(|v| v.name.clone().unwrap())
            .chain(g.initializer.iter().map(|t| t.name.clone().unwrap()))
            .collect();
        for n in &g.node {
            for i in &n.input {
                assert!(known.contains(i), "{:?} reads {i} before it exists", n.name);
            }
            known.extend(n.output.iter().cloned());
        }
        for o in ["coarse", "logits", "colours"] {
            assert!(known.contains(o), "output {o} is never written");
        }
        // Every parameter of the network (burn counts BatchNorm's running statistics too)
        // is in the file exactly once.
        let floats: usize = g
            .initializer
            .iter()
            .filter(|t| t.data_type == Some(DataType::Float as i32) && !t.dims.is_empty())
            .map(|t| t.dims.iter().product::<i64>() as usize)
            .sum();
        assert_eq!(floats, net.num_params());
        // It decodes back.
        let bytes = export_onnx(&net, &c).unwrap();
        let back = ModelProto::decode(bytes.as_slice()).unwrap();
        assert_eq!(back.graph.unwrap().node.len(), g.node.len());
    }
}
