//! The inference form of a [`PolicyNet`] (no gradients): the conv encoder's two convolutions folded into
//! dense matrices. On a 5 x 5 map a convolution is a fixed linear map (125 -> 500 values, then 320 -> 120),
//! so one matrix product replaces each; and the stride-1 pool after the second convolution, from 2 x 2 to
//! 1 x 1, is the max over its four positions. Maps are kept channels-last so that the pooling views and the
//! max run over contiguous channels. Same outputs as `PolicyNet::forward` up to float rounding, at a
//! fraction of the per-call cost of libtorch's convolution kernels on such small maps (see BENCHMARKS.md).
use tch::{nn, Kind, Tensor};

use super::{Encoder, PolicyNet, C1_OUT as C1, C2_OUT as C2, NORM_EPS};
use crate::features::SIDE;

enum Stem {
    /// `[125, 25 * C1]` columns in (h, w, c) order, then `[16 * C1, 4 * C2]` rows in (h, w, c) order and
    /// columns in (position, c) order.
    Conv {
        w1: Tensor,
        b1: Tensor,
        w2: Tensor,
        b2: Tensor,
    },
    /// The perceptron's first layer, transposed.
    Mlp { w1: Tensor, b1: Tensor },
}

pub struct FoldedNet {
    stem: Stem,
    /// The encoder's last linear layer (conv: `fc`, MLP: `l2`), transposed, with its normalisation.
    last_w: Tensor,
    last_b: Tensor,
    norm_w: Tensor,
    norm_b: Tensor,
    /// The normalised width (the encoder's hidden size), kept so a pass need not ask libtorch for it.
    hidden: i64,
    /// Floats per input row (the feature schema's length).
    inputs: i64,
    head_w: Tensor,
    head_b: Tensor,
    slope: Tensor,
}

fn affine(t: &Option<Tensor>) -> Tensor {
    t.as_ref()
        .expect("PolicyNet's normalisation is affine")
        .detach()
}

fn transposed(l: &nn::Linear) -> (Tensor, Tensor) {
    let b = l.bs.as_ref().expect("PolicyNet layers have biases");
    (l.ws.detach().tr().contiguous(), b.detach())
}

/// The linear map of a stride-1 convolution `conv` (bias left out, `padding` as built) on `[c, side, side]`
/// inputs, as a `[c * side * side, out]` matrix whose rows follow the inputs' (c, h, w) order: the images
/// of the unit basis.
fn dense_map(conv: &nn::Conv2D, padding: i64, c: i64, side: i64) -> Tensor {
    let n = c * side * side;
    let basis = Tensor::eye(n, (Kind::Float, conv.ws.device())).reshape([n, c, side, side]);
    basis
        .conv2d(
            &conv.ws,
            None::<Tensor>,
            [1, 1],
            [padding, padding],
            [1, 1],
            1,
        )
        .reshape([n, -1])
}

impl FoldedNet {
    pub fn new(net: &PolicyNet) -> FoldedNet {
        tch::no_grad(|| {
            let (stem, last, norm) = match &net.encoder {
                Encoder::Conv { c1, c2, fc, norm } => {
                    let side = SIDE as i64;
                    let bias = |conv: &nn::Conv2D, positions: i64| {
                        let b = conv
                            .bs
                            .as_ref()
                            .expect("PolicyNet convolutions have biases");
                        b.detach().repeat([positions])
                    };
                    // Output columns of conv 1: (c, h, w) -> (h, w, c).
                    let channels = net.config.features.channels() as i64;
                    let w1 = dense_map(c1, 1, channels, side)
                        .reshape([-1, C1, side, side])
                        .permute([0, 2, 3, 1])
                        .reshape([channels * side * side, -1]);
                    // Conv 2 on the pooled 4 x 4 map: rows (c, h, w) -> (h, w, c), columns
                    // (c, position) -> (position, c).
                    let inner = side - 1;
                    let w2 = dense_map(c2, 0, C1, inner)
                        .reshape([C1, inner, inner, C2, 4])
                        .permute([1, 2, 0, 4, 3])
                        .reshape([C1 * inner * inner, 4 * C2]);
                    let stem = Stem::Conv {
                        w1: w1.contiguous(),
                        b1: bias(c1, side * side),
                        w2: w2.contiguous(),
                        b2: bias(c2, 4),
                    };
                    (stem, fc, norm)
                }
                Encoder::Mlp { l1, l2, norm } => {
                    let (w1, b1) = transposed(l1);
                    (Stem::Mlp { w1, b1 }, l2, norm)
                }
            };
            let (last_w, last_b) = transposed(last);
            let (head_w, head_b) = transposed(&net.head);
            let hidden = last_w.size()[1];
            FoldedNet {
                stem,
                last_w,
                last_b,
                norm_w: affine(&norm.ws),
                norm_b: affine(&norm.bs),
                hidden,
                inputs: net.config.features.len() as i64,
                head_w,
                head_b,
                slope: net.slope.detach(),
            }
        })
    }

    /// Outputs `[B, 10]` for states `[B, C * 25]` (or `[B, C, 5, 5]`), as `PolicyNet::forward` computes them.
    pub fn forward(&self, xs: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let b = xs.size()[0];
            let x = xs.reshape([b, self.inputs]);
            let x = match &self.stem {
                Stem::Conv { w1, b1, w2, b2 } => {
                    let side = SIDE as i64;
                    let y = b1.addmm(&x, w1).reshape([b, side, side, C1]);
                    // 2 x 2 stride-1 pooling as two pairwise maxima, along w then h (fewer calls than
                    // four shifted views, the same values): 5 -> 4 positions each.
                    let pair = |y: &Tensor, dim: i64| {
                        y.narrow(dim, 0, side - 1)
                            .maximum(&y.narrow(dim, 1, side - 1))
                    };
                    let pooled = pair(&pair(&y, 2), 1);
                    let y = pooled.prelu(&self.slope).reshape([b, -1]);
                    let y = b2.addmm(&y, w2).reshape([b, 4, C2]).amax([1], false);
                    y.prelu(&self.slope)
                }
                Stem::Mlp { w1, b1 } => b1.addmm(&x, w1).prelu(&self.slope),
            };
            let x = self.last_b.addmm(&x, &self.last_w);
            let x = x.layer_norm(
                [self.hidden],
                Some(&self.norm_w),
                Some(&self.norm_b),
                NORM_EPS,
                false,
            );
            let x = x.prelu(&self.slope);
            self.head_b.addmm(&x, &self.head_w)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folded_outputs_equal_the_network_s() {
        super::super::assert_matches_network(&[1, 3, 64], |net, x| FoldedNet::new(net).forward(x));
    }
}
