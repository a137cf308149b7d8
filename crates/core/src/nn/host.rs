//! The actor's inference form on the host: its weights copied out once, and the forward pass as `gemm`
//! products on plain slices. A serving batch is a handful of states; libtorch spends about 30 us per pass on
//! dispatch (a dozen small ops), several times the arithmetic. Here the convolutions are im2col products
//! (each 3 x 3 window gathered into a row, one matrix product per layer for the whole batch: 25 rows per state
//! for conv 1, 4 for conv 2), which do only the convolution's own multiply-adds (half of the dense folded
//! form's). Used on CPU; CUDA keeps [`super::FoldedNet`].
use tch::{nn, Tensor};

use super::{Encoder, PolicyNet, C1_OUT, C2_OUT, NORM_EPS};
use crate::action::NUM_ACTIONS;
use crate::features::{MAX_CHANNELS, PLANE, SIDE};

/// Channel counts as the host lays them out: padded with zero channels to whole SIMD vectors (8 floats), so
/// that `gemm` multiplies every layer's buffers as they are instead of repacking them on each call (the
/// repacking cost as much as the products at serving batch sizes).
const fn padded(n: usize) -> usize {
    n.div_ceil(8) * 8
}
const C1P: usize = padded(C1_OUT as usize);
const C2P: usize = padded(C2_OUT as usize);
/// Side of the map after the first pooling (4), and of conv 2's unpadded output on it (2).
const INNER: usize = SIDE - 1;
const SIDE2: usize = INNER - 2;
const POSITIONS2: usize = SIDE2 * SIDE2;

/// A dense layer `y = x W + b` on rows of `inputs` values (padded inputs meet zero weights), writing rows of
/// `stride` values: the `outputs` real ones, then zeros.
struct Dense {
    /// Row-major `[inputs, stride]`.
    w: Vec<f32>,
    /// `stride` values, zero past `outputs`.
    b: Vec<f32>,
    inputs: usize,
    outputs: usize,
    stride: usize,
}

impl Dense {
    /// From weights `[groups, in, out]` and bias `[out]`, each group's inputs padded to `group_inputs`.
    fn new(w: &Tensor, b: &Tensor, group_inputs: i64) -> Dense {
        let (size, outputs) = (w.size(), b.size()[0]);
        assert_eq!(size.len(), 3, "weights are [groups, in, out]");
        assert_eq!(size[2], outputs, "weight shape matches the bias");
        assert!(group_inputs >= size[1], "padding only adds inputs");
        let stride = padded(outputs as usize) as i64;
        let w = w.constant_pad_nd([0, stride - outputs, 0, group_inputs - size[1]]);
        Dense {
            w: host_values(&w),
            b: host_values(&b.constant_pad_nd([0, stride - outputs])),
            inputs: (size[0] * group_inputs) as usize,
            outputs: outputs as usize,
            stride: stride as usize,
        }
    }

    /// A linear layer on rows of `inputs` values (at least its own input width).
    fn linear(l: &nn::Linear, inputs: usize) -> Dense {
        let b = l.bs.as_ref().expect("PolicyNet layers have biases");
        Dense::new(&l.ws.detach().tr().unsqueeze(0), &b.detach(), inputs as i64)
    }

    /// A 3 x 3 convolution as a product with its im2col rows, whose values run (kh, kw, c) with `channels`
    /// (at least the convolution's input channels) per window position.
    fn conv(c: &nn::Conv2D, channels: usize) -> Dense {
        let b = c.bs.as_ref().expect("PolicyNet convolutions have biases");
        let size = c.ws.size();
        let w =
            c.ws.detach()
                .permute([2, 3, 1, 0])
                .reshape([9, size[1], size[0]]);
        Dense::new(&w, &b.detach(), channels as i64)
    }

    /// `n` rows of `x` (`n * inputs`) -> `n * stride`, written into `out` (resized).
    fn apply(&self, x: &[f32], n: usize, out: &mut Vec<f32>) {
        let (k, m) = (self.inputs, self.stride);
        assert_eq!(x.len(), n * k, "input rows of {k} values");
        out.clear();
        for _ in 0..n {
            out.extend_from_slice(&self.b);
        }
        // The product as `out^T = W^T x^T` (m x n): `W^T` is column-major with unit row stride and m a whole
        // number of SIMD vectors, and `x^T` has unit row stride, so `gemm` packs neither (and a single row
        // takes its matrix-vector path).
        // SAFETY: `x` is n x k, `self.w` is k x m (checked in `new`), `out` is n x m, all row-major and
        // contiguous; the strides below describe exactly those buffers, and `out` does not alias the inputs.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                out.as_mut_ptr(),
                m as isize,
                1,
                true,
                self.w.as_ptr(),
                m as isize,
                1,
                x.as_ptr(),
                k as isize,
                1,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
}

/// A float tensor's values in row-major order, on the host.
fn host_values(t: &Tensor) -> Vec<f32> {
    let flat = t.to_device(tch::Device::Cpu).contiguous().reshape([-1]);
    Vec::<f32>::try_from(&flat).expect("PolicyNet's tensors are f32")
}

enum HostStem {
    Conv { l1: Dense, l2: Dense },
    Mlp { l1: Dense },
}

pub struct HostNet {
    stem: HostStem,
    last: Dense,
    norm_w: Vec<f32>,
    norm_b: Vec<f32>,
    head: Dense,
    slope: f32,
    /// The most values one state takes in any intermediate buffer, so a pass allocates each buffer once.
    widest: usize,
    /// Planes of an input row (the feature schema's).
    channels: usize,
}

fn leaky(v: &mut [f32], slope: f32) {
    v.iter_mut().for_each(|x| {
        if *x < 0.0 {
            *x *= slope
        }
    });
}

/// 2 x 2 stride-1 max pooling of channels-last `[n, 5, 5, C1P]` maps into `[n, 4, 4, C1P]`. Whole pixels
/// as fixed-size arrays, so the channel loop compiles to vector maxima without bounds checks.
fn pool_first(y: &[f32], n: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(n * INNER * INNER * C1P, 0.0);
    let maps = y.chunks_exact(SIDE * SIDE * C1P);
    for (map, pooled) in maps.zip(out.chunks_exact_mut(INNER * INNER * C1P)) {
        let px = |h: usize, w: usize| -> &[f32; C1P] {
            map[(h * SIDE + w) * C1P..][..C1P].try_into().unwrap()
        };
        for (i, o) in pooled.chunks_exact_mut(C1P).enumerate() {
            let o: &mut [f32; C1P] = o.try_into().unwrap();
            let (h, w) = (i / INNER, i % INNER);
            let (a, b, c, d) = (px(h, w), px(h, w + 1), px(h + 1, w), px(h + 1, w + 1));
            for k in 0..C1P {
                o[k] = a[k].max(b[k]).max(c[k].max(d[k]));
            }
        }
    }
}

/// The 3 x 3 windows of one channels-last `side x side` map with `channels` values per pixel, appended to
/// `out` as im2col rows in (kh, kw, c) order, one per output position (`side - 2` squared, row by row). Each
/// window row is one contiguous copy.
fn gather_windows(map: &[f32], side: usize, channels: usize, out: &mut Vec<f32>) {
    for h in 0..side - 2 {
        for w in 0..side - 2 {
            for kh in 0..3 {
                let at = ((h + kh) * side + w) * channels;
                out.extend_from_slice(&map[at..at + 3 * channels]);
            }
        }
    }
}

/// im2col of conv 1 (3 x 3, padding 1) on `[n, C, 5, 5]` inputs in (c, h, w) order: a row of 9 C values per
/// output position. Each state is first laid out channels-last with its zero border.
fn windows_first(x: &[f32], n: usize, channels: usize, out: &mut Vec<f32>) {
    const PADDED: usize = SIDE + 2;
    out.clear();
    let mut border = [0f32; PADDED * PADDED * MAX_CHANNELS];
    let map = &mut border[..PADDED * PADDED * channels];
    for s in x.chunks_exact(channels * PLANE).take(n) {
        for (c, plane) in s.chunks_exact(PLANE).enumerate() {
            for (i, &v) in plane.iter().enumerate() {
                map[((i / SIDE + 1) * PADDED + i % SIDE + 1) * channels + c] = v;
            }
        }
        gather_windows(map, PADDED, channels, out);
    }
}

/// im2col of conv 2 (3 x 3, no padding) on channels-last `[n, 4, 4, C1P]` maps: a row of 9 * C1P values per
/// output position (2 x 2 of them).
fn windows_second(p: &[f32], n: usize, out: &mut Vec<f32>) {
    out.clear();
    for s in p.chunks_exact(INNER * INNER * C1P).take(n) {
        gather_windows(s, INNER, C1P, out);
    }
}

/// The max over the four positions of `[n, 4, C2P]` maps (the last pooling, 2 x 2 -> 1 x 1): `[n, C2P]`.
fn pool_last(y: &[f32], n: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(n * C2P, 0.0);
    for (map, o) in y
        .chunks_exact(POSITIONS2 * C2P)
        .zip(out.chunks_exact_mut(C2P))
    {
        let o: &mut [f32; C2P] = o.try_into().unwrap();
        o.copy_from_slice(&map[..C2P]);
        for p in map.chunks_exact(C2P).skip(1) {
            let p: &[f32; C2P] = p.try_into().unwrap();
            for k in 0..C2P {
                o[k] = o[k].max(p[k]);
            }
        }
    }
}

impl HostNet {
    /// Copies `net`'s weights to the host (`net` may live on any device).
    pub fn new(net: &PolicyNet) -> HostNet {
        let (stem, last, norm) = tch::no_grad(|| match &net.encoder {
            Encoder::Conv { c1, c2, fc, norm } => (
                HostStem::Conv {
                    l1: Dense::conv(c1, net.config.features.channels()),
                    l2: Dense::conv(c2, C1P),
                },
                Dense::linear(fc, C2P),
                norm,
            ),
            Encoder::Mlp { l1, l2, norm } => {
                let l1 = Dense::linear(l1, net.config.features.len());
                let l2 = Dense::linear(l2, l1.stride);
                (HostStem::Mlp { l1 }, l2, norm)
            }
        });
        let affine = |t: &Option<Tensor>| {
            host_values(
                &t.as_ref()
                    .expect("PolicyNet's normalisation is affine")
                    .detach(),
            )
        };
        let head = tch::no_grad(|| Dense::linear(&net.head, last.stride));
        assert_eq!(head.outputs, NUM_ACTIONS, "the head scores every action");
        let stem_widths = match &stem {
            HostStem::Conv { l1, l2 } => vec![
                SIDE * SIDE * l1.inputs,
                SIDE * SIDE * l1.stride,
                POSITIONS2 * l2.inputs,
                POSITIONS2 * l2.stride,
            ],
            HostStem::Mlp { l1 } => vec![l1.stride],
        };
        let widest = stem_widths
            .into_iter()
            .chain([last.stride, head.stride])
            .max()
            .unwrap_or(0);
        HostNet {
            stem,
            last,
            norm_w: affine(&norm.ws),
            norm_b: affine(&norm.bs),
            head,
            slope: net.config.leaky_slope as f32,
            widest,
            channels: net.config.features.channels(),
        }
    }

    /// Outputs (`n * 10`) for `n` normalised feature rows (`n * C * 25`), as `PolicyNet::forward` computes
    /// them.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let len = self.channels * PLANE;
        assert_eq!(x.len() % len, 0, "rows of {len} features");
        let n = x.len() / len;
        let (mut a, mut b) = (
            Vec::with_capacity(n * self.widest),
            Vec::with_capacity(n * self.widest),
        );
        match &self.stem {
            HostStem::Conv { l1, l2 } => {
                windows_first(x, n, self.channels, &mut a);
                l1.apply(&a, n * SIDE * SIDE, &mut b);
                pool_first(&b, n, &mut a);
                leaky(&mut a, self.slope);
                windows_second(&a, n, &mut b);
                l2.apply(&b, n * POSITIONS2, &mut a);
                pool_last(&a, n, &mut b);
                leaky(&mut b, self.slope);
            }
            HostStem::Mlp { l1 } => {
                l1.apply(x, n, &mut b);
                leaky(&mut b, self.slope);
            }
        }
        self.last.apply(&b, n, &mut a);
        for row in a.chunks_exact_mut(self.last.stride) {
            // The padding stays zero: it meets the head's zero weights.
            let row = &mut row[..self.last.outputs];
            self.normalise(row);
            leaky(row, self.slope);
        }
        self.head.apply(&a, n, &mut b);
        // Each row's real outputs moved to the front, in place (a row never moves right).
        let stride = self.head.stride;
        for i in 0..n {
            b.copy_within(i * stride..i * stride + NUM_ACTIONS, i * NUM_ACTIONS);
        }
        b.truncate(n * NUM_ACTIONS);
        b
    }

    /// Layer normalisation of one row, with the biased variance and the affine map of `nn::layer_norm`.
    fn normalise(&self, row: &mut [f32]) {
        let len = row.len() as f32;
        let mean = row.iter().sum::<f32>() / len;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / len;
        let inv = 1.0 / (var + NORM_EPS as f32).sqrt();
        for ((v, w), b) in row.iter_mut().zip(&self.norm_w).zip(&self.norm_b) {
            *v = (*v - mean) * inv * w + b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_outputs_equal_the_network_s() {
        super::super::assert_matches_network(&[1, 3, 64, 300], |net, x| {
            let rows = Vec::<f32>::try_from(&x.reshape([-1])).unwrap();
            let out = HostNet::new(net).forward(&rows);
            Tensor::from_slice(&out).view([x.size()[0], NUM_ACTIONS as i64])
        });
    }
}
