//! Reproducible initialisation: burn's initialisers draw from the backend's generator,
//! which `Device::seed` does not make repeatable on flex (its parallel RNG). Training runs
//! and `treeon-train init-model --seed` need the same network from the same seed, so the
//! weights and biases are redrawn here from a ChaCha stream in the module's fixed visiting
//! order, with burn's default distributions: Kaiming-uniform with gain 1/√3, i.e.
//! U(−1/√fan_in, 1/√fan_in), for weights and biases alike. Norm scales and shifts and the
//! BatchNorm statistics keep their constant initial values.

use burn::module::{Module, ModuleMapper, Param};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{ModelConfig, Network};

/// Why a network cannot grow the height context or a hidden colour layer.
#[derive(Debug, thiserror::Error)]
pub enum GrowError {
    #[error("the target configuration has no height context")]
    NoContext,
    #[error("only a network with the plain height features (4 per query) grows the context")]
    NotPlainHeights,
    #[error(
        "the first decoder layer takes {found} inputs, the configuration before the context {expected}"
    )]
    Shape { found: usize, expected: usize },
    #[error("the first decoder layer is residual: its width would no longer match its input")]
    Residual,
    #[error("the target configuration has no hidden colour layer")]
    NoColourLayer,
    #[error("the network has a hidden colour layer already")]
    HasColourLayer,
}

struct Reinit {
    rng: ChaCha8Rng,
    path: Vec<String>,
    /// fan-in of the last weight seen (its bias follows it in field order).
    fan_in: usize,
}

impl ModuleMapper for Reinit {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let field = self.path.last().map(String::as_str).unwrap_or("");
        let dims = param.dims();
        let fan_in = match (field, D) {
            // Linear weights are [in, out]; convolutions [out, in, k…].
            ("weight", 2) => dims[0],
            ("weight", _) if D > 2 => dims[1..].iter().product(),
            ("bias", 1) => self.fan_in,
            _ => return param,
        };
        if field == "weight" {
            self.fan_in = fan_in;
        }
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = (0..n)
            .map(|_| self.rng.random_range(-bound..bound))
            .collect();
        param.map(|t| {
            let fresh = Tensor::from_data(TensorData::new(values, dims), &t.device());
            // A new tensor does not track gradients: keep the parameter trainable.
            if t.is_require_grad() {
                fresh.require_grad()
            } else {
                fresh
            }
        })
    }
}

impl Network {
    /// A network of shape `c` initialised from `seed`: the same weights for the same seed on
    /// every run and machine.
    pub fn new_seeded(c: &ModelConfig, device: &Device, seed: u64) -> Self {
        Network::new(c, device).map(&mut Reinit {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7265_696e_6974),
            path: Vec::new(),
            fan_in: 1,
        })
    }
}

/// `w` (`[in, out]`) with `n` zero rows inserted before row `at`: `n` more inputs that
/// do not change the layer's output until training moves them.
fn insert_zero_rows(p: Param<Tensor<2>>, at: usize, n: usize) -> Param<Tensor<2>> {
    p.map(|w| {
        let [rows, cols] = w.dims();
        let trainable = w.is_require_grad();
        let zeros = Tensor::<2>::zeros([n, cols], &w.device());
        let grown = Tensor::cat(
            vec![
                w.clone().slice([0..at, 0..cols]),
                zeros,
                w.slice([at..rows, 0..cols]),
            ],
            0,
        )
        .detach();
        if trainable {
            grown.require_grad()
        } else {
            grown
        }
    })
}

impl Network {
    /// This network (height features without the context) grown to `c`, its shape with
    /// the height context: the context's inputs enter the first decoder layer and the
    /// colour head at zero weight, so the grown network answers as this one until trained.
    pub fn grow_height_context(mut self, c: &ModelConfig) -> Result<Self, GrowError> {
        let base = crate::local::HEIGHT_FEATURES;
        let n = crate::local::CONTEXT_FEATURES;
        if !c.height_context {
            return Err(GrowError::NoContext);
        }
        if !self.height_features || self.height_dims != base {
            return Err(GrowError::NotPlainHeights);
        }
        let (found, expected) = (
            self.layers[0].features.weight.dims()[0],
            c.query_dims() + c.local_dims() - n,
        );
        if found != expected {
            return Err(GrowError::Shape { found, expected });
        }
        if self.layers[0].residual {
            return Err(GrowError::Residual);
        }
        // Both inputs hold [Fourier, heights, (context), pixels]; the colour head's starts
        // with the last decoder layer's features.
        let at = c.query_dims() + base;
        let first = &mut self.layers[0].features;
        first.weight = insert_zero_rows(first.weight.clone(), at, n);
        let last = self.occupancy.weight.dims()[0];
        self.colour.weight = insert_zero_rows(self.colour.weight.clone(), last + at, n);
        self.height_dims = c.height_dims();
        Ok(self)
    }
}

/// Zeros of `t`'s shape, trainable where `t` is.
fn zeros_keeping_grad<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    let zeros = t.zeros_like().detach();
    if t.is_require_grad() {
        zeros.require_grad()
    } else {
        zeros
    }
}

impl Network {
    /// This network (the colour head's linear map alone) grown to `c`, its shape with a
    /// hidden colour layer of `c.colour_hidden`: the hidden layer drawn from `seed`, its
    /// output layer at zero, so the grown network answers as this one until trained.
    pub fn grow_colour_mlp(mut self, c: &ModelConfig, seed: u64) -> Result<Self, GrowError> {
        if c.colour_hidden == 0 {
            return Err(GrowError::NoColourLayer);
        }
        if self.colour_mlp.is_some() {
            return Err(GrowError::HasColourLayer);
        }
        let device = self.colour.weight.val().device();
        // The linear map reads [features, Fourier, local]; the hidden layer [features, local],
        // as wide as the configuration's (so the height context must have grown first).
        let inputs = self.colour.weight.dims()[0] - (3 + 6 * self.bands);
        let expected = self.occupancy.weight.dims()[0] + c.local_dims();
        if inputs != expected {
            return Err(GrowError::Shape {
                found: inputs,
                expected,
            });
        }
        let mut mlp =
            super::layers::ColourMlp::new(inputs, c.colour_hidden, &device).map(&mut Reinit {
                rng: ChaCha8Rng::seed_from_u64(seed ^ 0x636f_6c6f_7572),
                path: Vec::new(),
                fan_in: 1,
            });
        mlp.out.weight = mlp.out.weight.map(zeros_keeping_grad);
        mlp.out.bias = mlp.out.bias.map(|b| b.map(zeros_keeping_grad));
        self.colour_mlp = Some(mlp);
        Ok(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits(net: &Network, c: &ModelConfig) -> Vec<f32> {
        let d = Device::flex();
        let v = |n: usize| (0..n).map(|i| (i % 13) as f32 / 13.0).collect::<Vec<f32>>();
        let px = c.image_px;
        net.forward(
            Tensor::from_data(TensorData::new(v(3 * px * px), [1, 3, px, px]), &d),
            Tensor::from_data(
                TensorData::new(v(3 * c.dsm_points), [1, c.dsm_points, 3]),
                &d,
            ),
            Tensor::from_data(TensorData::new(v(60), [1, 20, 3]), &d),
        )
        .logits
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
    }

    #[test]
    fn same_seed_same_network_other_seed_other_network() {
        let c = ModelConfig::tiny();
        let d = Device::flex();
        let a = logits(&Network::new_seeded(&c, &d, 4), &c);
        let b = logits(&Network::new_seeded(&c, &d, 4), &c);
        let other = logits(&Network::new_seeded(&c, &d, 5), &c);
        assert_eq!(a, b);
        assert_ne!(a, other);
    }

    #[test]
    fn seeded_parameters_stay_trainable() {
        use burn::module::ModuleVisitor;
        struct Count(usize, usize);
        impl ModuleVisitor for Count {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0 += 1;
                self.1 += usize::from(p.val().is_require_grad());
            }
        }
        let d = Device::flex().autodiff();
        let c = ModelConfig::tiny();
        let (mut a, mut b) = (Count(0, 0), Count(0, 0));
        Network::new(&c, &d).visit(&mut a);
        Network::new_seeded(&c, &d, 3).visit(&mut b);
        assert!(a.1 > 0);
        assert_eq!(
            a.1, b.1,
            "trainable tensors: burn's init {}, seeded {}",
            a.1, b.1
        );
    }

    /// The grown network answers as the one it grew from, whatever its context inputs hold.
    #[test]
    fn a_network_grown_to_the_height_context_answers_as_before() {
        use crate::network::LocalInputs;
        let d = Device::flex();
        let old = ModelConfig::tiny_local();
        let new = ModelConfig {
            height_context: true,
            ..old.clone()
        };
        let net = Network::new_seeded(&old, &d, 2);
        let grown = net.clone().grow_height_context(&new).unwrap();
        let (n, px, side) = (20, old.image_px, old.pixel_map_side());
        let v = |n: usize, k: usize| {
            (0..n)
                .map(|i| (i % k) as f32 / k as f32)
                .collect::<Vec<f32>>()
        };
        let base = crate::local::HEIGHT_FEATURES;
        let plain = v(n * base, 7);
        let run = |net: &Network, dims: usize, context: f32| {
            // Each query's plain height features, then `context` in every context input.
            let h: Vec<f32> = plain
                .chunks(base)
                .flat_map(|q| {
                    q.iter()
                        .copied()
                        .chain(std::iter::repeat_n(context, dims - base))
                })
                .collect();
            let local = LocalInputs {
                heights: Some(Tensor::from_data(TensorData::new(h, [1, n, dims]), &d)),
                taps: Some((
                    Tensor::from_data(
                        TensorData::new(
                            (0..4 * n as i64)
                                .map(|i| i % (side * side) as i64)
                                .collect::<Vec<i64>>(),
                            [1, 4 * n],
                        ),
                        &d,
                    ),
                    Tensor::from_data(TensorData::new(vec![0.25f32; 4 * n], [1, n, 4]), &d),
                )),
            };
            let out = net.forward_local(
                Tensor::from_data(TensorData::new(v(3 * px * px, 13), [1, 3, px, px]), &d),
                Tensor::from_data(
                    TensorData::new(v(3 * old.dsm_points, 11), [1, old.dsm_points, 3]),
                    &d,
                ),
                Tensor::from_data(TensorData::new(v(3 * n, 5), [1, n, 3]), &d),
                Some(&local),
            );
            let mut all = out.logits.into_data().try_to_vec::<f32>().unwrap();
            all.extend(out.colours.into_data().try_to_vec::<f32>().unwrap());
            all
        };
        let before = run(&net, old.height_dims(), 0.0);
        for context in [0.0, 0.7, -3.0] {
            let after = run(&grown, new.height_dims(), context);
            assert_eq!(before.len(), after.len());
            for (a, b) in before.iter().zip(&after) {
                assert!((a - b).abs() < 1e-5, "context {context}: {a} against {b}");
            }
        }
        // Only a plain height-feature network grows; the grown one does not grow again.
        assert!(matches!(
            grown.grow_height_context(&new),
            Err(GrowError::NotPlainHeights)
        ));
        assert!(matches!(
            Network::new(&ModelConfig::tiny(), &d).grow_height_context(&new),
            Err(GrowError::NotPlainHeights)
        ));
        // Weights of another shape than the configuration says: refused, not grown.
        let wide = ModelConfig {
            fourier_bands: 3,
            ..new.clone()
        };
        assert!(matches!(
            net.clone().grow_height_context(&wide),
            Err(GrowError::Shape { .. })
        ));
        assert!(matches!(
            net.grow_height_context(&old),
            Err(GrowError::NoContext)
        ));
    }

    /// The grown colour layer starts silent; trained alone, it moves the colours and
    /// nothing else.
    #[test]
    fn a_grown_colour_layer_answers_as_before_and_trains_alone() {
        // On the training device, as `fit` grows and trains it.
        let d = Device::flex().autodiff();
        let old = ModelConfig::tiny();
        let new = ModelConfig {
            colour_hidden: 6,
            ..old.clone()
        };
        let net = Network::new_seeded(&old, &d, 2);
        let grown = net.clone().grow_colour_mlp(&new, 9).unwrap();
        let px = old.image_px;
        let v = |n: usize, k: usize| {
            (0..n)
                .map(|i| (i % k) as f32 / k as f32)
                .collect::<Vec<f32>>()
        };
        let run = |net: &Network, d: &Device| {
            let out = net.forward(
                Tensor::from_data(TensorData::new(v(3 * px * px, 13), [1, 3, px, px]), d),
                Tensor::from_data(
                    TensorData::new(v(3 * old.dsm_points, 11), [1, old.dsm_points, 3]),
                    d,
                ),
                Tensor::from_data(TensorData::new(v(60, 5), [1, 20, 3]), d),
            );
            (out.logits, out.colours)
        };
        let flat = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
        let flat3 = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
        let (l0, c0) = run(&net, &d);
        let (l1, c1) = run(&grown, &d);
        assert_eq!(flat(l0), flat(l1));
        assert_eq!(flat3(c0), flat3(c1));
        assert!(matches!(
            grown.clone().grow_colour_mlp(&new, 9),
            Err(GrowError::HasColourLayer)
        ));
        assert!(matches!(
            net.clone().grow_colour_mlp(&old, 9),
            Err(GrowError::NoColourLayer)
        ));
        // Local inputs the network does not have: refused, not grown short.
        let local = ModelConfig {
            height_features: true,
            ..new.clone()
        };
        assert!(matches!(
            net.grow_colour_mlp(&local, 9),
            Err(GrowError::Shape { .. })
        ));
        // One gradient step on every output, the colour head alone trainable.
        let trainable = grown.colour_head_only();
        let (l, c) = run(&trainable, &d);
        let (l_frozen, c_frozen) = (flat(l.clone()), flat3(c.clone()));
        let loss = l.mean() + c.mean();
        let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &trainable);
        let mut sgd = burn::optim::SgdConfig::new().init();
        let stepped = sgd.step(0.5, trainable, grads);
        let (l2, c2) = run(&stepped, &d);
        // (Frozen, its BatchNorm uses the running statistics: compare with it frozen.)
        assert_eq!(l_frozen, flat(l2), "the occupancy moved");
        assert_ne!(c_frozen, flat3(c2), "the colours did not move");
        assert!(stepped.colour_mlp.is_some());
    }

    #[test]
    fn weights_follow_the_kaiming_bound() {
        let c = ModelConfig::tiny();
        let net = Network::new_seeded(&c, &Device::flex(), 1);
        let w = net.layers[0].features.weight.val();
        let fan_in = w.dims()[0] as f32;
        let v = w.into_data().try_to_vec::<f32>().unwrap();
        let bound = 1.0 / fan_in.sqrt();
        assert!(v.iter().all(|x| x.abs() <= bound));
        let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        assert!(max > 0.8 * bound, "{max} vs {bound}");
    }
}
