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
