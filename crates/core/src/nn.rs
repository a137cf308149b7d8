//! The networks, defined once: an encoder of the `[C, 5, 5]` state tensor (C planes of the feature schema)
//! and a 10-way head. The actor, the critics and every baseline are this `PolicyNet` under a different
//! variable-store path.
use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Tensor};

use crate::action::NUM_ACTIONS;
use crate::features::{Schema, SIDE};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    /// The authors' encoder: two 3x3 convolutions with stride-1 max pooling, then Linear(30, hidden).
    Conv,
    /// A two-layer perceptron over the flattened features.
    Mlp,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    pub encoder: EncoderKind,
    pub hidden: i64,
    /// Slope of the LeakyReLU activations (the authors used 0.2).
    pub leaky_slope: f64,
    /// The feature schema of the network's input (a manifest without it predates v2: v1).
    #[serde(default)]
    pub features: Schema,
}

/// The widest hidden layer a checkpoint may ask for: a guard against manifests that would allocate absurdly.
pub const MAX_HIDDEN: i64 = 4096;

impl NetConfig {
    /// Sizes libtorch can build (a zero or negative width would make it panic while initialising).
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=MAX_HIDDEN).contains(&self.hidden) {
            return Err(format!(
                "hidden width {} must lie in 1..={MAX_HIDDEN}",
                self.hidden
            ));
        }
        if !(0.0..1.0).contains(&self.leaky_slope) {
            return Err(format!(
                "leaky_slope {} must lie in [0, 1)",
                self.leaky_slope
            ));
        }
        Ok(())
    }
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            encoder: EncoderKind::Conv,
            hidden: 64,
            leaky_slope: 0.2,
            features: Schema::V1,
        }
    }
}

/// Channels of the conv encoder's two 3x3 convolutions (the first padded by 1, the second unpadded).
const C1_OUT: i64 = 20;
const C2_OUT: i64 = 30;
/// Epsilon of the encoder's layer normalisation (tch's default, named for the folded form).
const NORM_EPS: f64 = 1e-5;

mod folded;
mod host;
pub use folded::FoldedNet;
pub use host::HostNet;

// One encoder per network, built once: the size difference between variants does not matter.
#[allow(clippy::large_enum_variant)]
enum Encoder {
    Conv {
        c1: nn::Conv2D,
        c2: nn::Conv2D,
        fc: nn::Linear,
        norm: nn::LayerNorm,
    },
    Mlp {
        l1: nn::Linear,
        l2: nn::Linear,
        norm: nn::LayerNorm,
    },
}

/// Encoder + linear head to 10 outputs (logits for a policy, Q values for a critic).
pub struct PolicyNet {
    encoder: Encoder,
    head: nn::Linear,
    slope: Tensor,
    pub config: NetConfig,
}

/// Stride-1 2x2 max pooling as the max of four shifted views: identical output, several times faster forward
/// than the stock kernel on 5x5 maps (docs/performance.md), but slower backward, so only used without gradients.
fn max_pool_shifted(x: &Tensor) -> Tensor {
    let (h, w) = (x.size()[2], x.size()[3]);
    let v = |dh: i64, dw: i64| x.narrow(2, dh, h - 1).narrow(3, dw, w - 1);
    v(0, 0)
        .maximum(&v(0, 1))
        .maximum(&v(1, 0).maximum(&v(1, 1)))
}

impl PolicyNet {
    pub fn new(p: &nn::Path, config: &NetConfig) -> PolicyNet {
        PolicyNet::with_outputs(p, config, NUM_ACTIONS as i64)
    }

    /// The same encoder with a head of `outputs` values (1 for a state-value network).
    pub fn with_outputs(p: &nn::Path, config: &NetConfig, outputs: i64) -> PolicyNet {
        let h = config.hidden;
        let norm_config = nn::LayerNormConfig {
            eps: NORM_EPS,
            ..Default::default()
        };
        let encoder = match config.encoder {
            EncoderKind::Conv => Encoder::Conv {
                c1: nn::conv2d(
                    p / "c1",
                    config.features.channels() as i64,
                    C1_OUT,
                    3,
                    nn::ConvConfig {
                        padding: 1,
                        ..Default::default()
                    },
                ),
                c2: nn::conv2d(p / "c2", C1_OUT, C2_OUT, 3, Default::default()),
                fc: nn::linear(p / "fc", C2_OUT, h, Default::default()),
                norm: nn::layer_norm(p / "norm", vec![h], norm_config),
            },
            EncoderKind::Mlp => Encoder::Mlp {
                l1: nn::linear(
                    p / "l1",
                    config.features.len() as i64,
                    h,
                    Default::default(),
                ),
                l2: nn::linear(p / "l2", h, h, Default::default()),
                norm: nn::layer_norm(p / "norm", vec![h], norm_config),
            },
        };
        let head = nn::linear(p / "head", h, outputs, Default::default());
        let slope = Tensor::from_slice(&[config.leaky_slope as f32]).to_device(p.device());
        PolicyNet {
            encoder,
            head,
            slope,
            config: config.clone(),
        }
    }

    /// LeakyReLU(slope). Without gradients, prelu with a constant weight does it in one kernel
    /// (`Tensor::leaky_relu` fixes the slope at 0.01); but prelu's backward also reduces a weight gradient in
    /// a scalar loop, the largest single cost of a training step, so a pass with gradients uses
    /// `relu(x) - relu(-slope * x)`: the same values bit for bit, and a backward of vectorised kernels.
    fn act(&self, x: &Tensor, grad: bool) -> Tensor {
        if grad {
            x.relu() - (x * -self.config.leaky_slope).relu()
        } else {
            x.prelu(&self.slope)
        }
    }

    /// Outputs `[B, 10]` for a batch of states `[B, C, 5, 5]` (or `[B, C * 25]`). `grad` picks the pooling kernel
    /// that is fastest for a pass with or without back-propagation; both compute the same values.
    pub fn forward(&self, xs: &Tensor, grad: bool) -> Tensor {
        self.forward_shifted(xs, None, grad)
    }

    /// `forward` with a conditioning `shift` (`[B, hidden]`, e.g. a driver embedding or a history summary)
    /// added to the encoder's last linear layer before its normalisation.
    pub fn forward_shifted(&self, xs: &Tensor, shift: Option<&Tensor>, grad: bool) -> Tensor {
        self.encode(xs, shift, grad).apply(&self.head)
    }

    /// Name (below the network's path) of the bias that `shift` adds to: a constant shift folds into it
    /// exactly, so a network conditioned on a fixed value is served as a plain `PolicyNet`.
    pub fn shift_bias(&self) -> &'static str {
        match self.encoder {
            Encoder::Conv { .. } => "fc.bias",
            Encoder::Mlp { .. } => "l2.bias",
        }
    }

    /// The encoder's `[B, hidden]` output.
    pub fn encode(&self, xs: &Tensor, shift: Option<&Tensor>, grad: bool) -> Tensor {
        let shifted = |x: Tensor| match shift {
            Some(s) => x + s,
            None => x,
        };
        let b = xs.size()[0];
        match &self.encoder {
            Encoder::Conv { c1, c2, fc, norm } => {
                let pool = |x: &Tensor| {
                    if grad {
                        x.max_pool2d([2, 2], [1, 1], [0, 0], [1, 1], false)
                    } else {
                        max_pool_shifted(x)
                    }
                };
                let channels = self.config.features.channels() as i64;
                let x = xs.reshape([b, channels, SIDE as i64, SIDE as i64]);
                // The activation is monotone, so it commutes with max pooling: applying it after the pool
                // gives the authors' conv -> act -> pool exactly, on a smaller map.
                let x = self.act(&pool(&x.apply(c1)), grad);
                let x = self.act(&pool(&x.apply(c2)), grad);
                self.act(&norm.forward(&shifted(x.flatten(1, -1).apply(fc))), grad)
            }
            Encoder::Mlp { l1, l2, norm } => {
                let x = xs.reshape([b, self.config.features.len() as i64]);
                let x = self.act(&x.apply(l1), grad);
                self.act(&norm.forward(&shifted(x.apply(l2))), grad)
            }
        }
    }
}

/// The trajectory so far (TrajGAIL's variable-length MDP): a GRU over the (state encoding, action) pairs of
/// the steps taken, projected to the shift that conditions a [`PolicyNet`] on them. Step `t` sees steps `< t`.
pub struct HistoryEncoder {
    gru: nn::GRU,
    proj: nn::Linear,
}

impl HistoryEncoder {
    /// `state_dim` is the width of the state encodings (the `PolicyNet`'s hidden), `hidden` the GRU's.
    pub fn new(p: &nn::Path, state_dim: i64, hidden: i64) -> HistoryEncoder {
        let input = state_dim + NUM_ACTIONS as i64;
        HistoryEncoder {
            gru: nn::gru(p / "gru", input, hidden, Default::default()),
            proj: nn::linear(p / "proj", hidden, state_dim, Default::default()),
        }
    }

    fn input(z: &Tensor, a: &Tensor) -> Tensor {
        Tensor::cat(&[z.shallow_clone(), a.onehot(NUM_ACTIONS as i64)], -1)
    }

    /// Shifts `[B, T, state_dim]` for padded sequences of encodings `z` `[B, T, state_dim]` and actions
    /// `a` `[B, T]`: step `t`'s shift summarises steps `0..t` (zero history at `t = 0`).
    pub fn shifts(&self, z: &Tensor, a: &Tensor) -> Tensor {
        use tch::nn::RNN;
        let (out, _) = self.gru.seq(&Self::input(z, a));
        let t = out.size()[1];
        let before = Tensor::cat(
            &[out.zeros_like().narrow(1, 0, 1), out.narrow(1, 0, t - 1)],
            1,
        );
        self.proj.forward(&before)
    }

    /// Empty histories for `n` trajectories (a `[1, n, hidden]` GRU state).
    pub fn start(&self, n: i64) -> Tensor {
        use tch::nn::RNN;
        self.gru.zero_state(n).0
    }

    /// The shift `[n, state_dim]` for GRU states `h` `[1, n, hidden]`.
    pub fn shift(&self, h: &Tensor) -> Tensor {
        self.proj.forward(&h.squeeze_dim(0))
    }

    /// GRU states after one more step (encodings `z` `[n, state_dim]`, actions `a` `[n]`).
    pub fn advance(&self, h: &Tensor, z: &Tensor, a: &Tensor) -> Tensor {
        use tch::nn::RNN;
        self.gru
            .step(&Self::input(z, a), &nn::GRUState(h.shallow_clone()))
            .0
    }
}

/// Checks an inference form against `PolicyNet::forward` on random networks of every encoder (all of
/// `EncoderKind`'s variants, so a new encoder must pass too), two widths and every feature schema: `forward`
/// gives the form's `[b, 10]` outputs of `net` for `[b, C, 5, 5]` inputs; they must agree within 1e-5.
#[cfg(test)]
fn assert_matches_network(batches: &[i64], forward: impl Fn(&PolicyNet, &Tensor) -> Tensor) {
    use clap::ValueEnum;
    use tch::{Device, Kind};
    // Widths that are and are not whole SIMD vectors (the host form pads them).
    let shapes = EncoderKind::value_variants().iter().flat_map(|&encoder| {
        Schema::ALL
            .into_iter()
            .flat_map(move |features| [(encoder, 64, features), (encoder, 13, features)])
    });
    for (encoder, hidden, features) in shapes {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = NetConfig {
            encoder,
            hidden,
            features,
            ..Default::default()
        };
        let net = PolicyNet::new(&vs.root(), &config);
        let channels = features.channels() as i64;
        for &b in batches {
            let x = Tensor::randn([b, channels, 5, 5], (Kind::Float, Device::Cpu)) * 2.0;
            let want = tch::no_grad(|| net.forward(&x, false));
            let got = forward(&net, &x);
            assert_eq!(got.size(), vec![b, NUM_ACTIONS as i64]);
            let diff = (&want - &got).abs().max().double_value(&[]);
            let scale = want.abs().max().double_value(&[]);
            assert!(
                diff <= 1e-5 * (1.0 + scale),
                "{encoder:?} hidden {hidden} {features:?} batch {b}: {diff}"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn both_poolings_agree_and_shapes_hold() {
        tch::manual_seed(0);
        for &enc in <EncoderKind as clap::ValueEnum>::value_variants() {
            let vs = nn::VarStore::new(Device::Cpu);
            let net = PolicyNet::new(
                &vs.root(),
                &NetConfig {
                    encoder: enc,
                    hidden: 64,
                    leaky_slope: 0.2,
                    features: Schema::V1,
                },
            );
            let x = Tensor::randn([7, 5, 5, 5], (Kind::Float, Device::Cpu));
            let a = net.forward(&x, true);
            let b = tch::no_grad(|| net.forward(&x, false));
            assert_eq!(a.size(), vec![7, 10]);
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{enc:?}: {diff}");
        }
    }
}
