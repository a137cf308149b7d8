//! A policy head turns each state's 10 network outputs into a distribution over the moves, on the host: the
//! outputs are copied out anyway, and 10 values a row cost less here than the half-dozen libtorch calls of
//! a masked softmax on a tensor (a fixed cost per batch that dominates small serving batches).
//!
//! Whatever the network gives, every row comes out a distribution: finite, summing to 1, zero on every
//! masked move. A row whose allowed outputs are not all finite (hostile or broken inputs can overflow the
//! network) gets the uniform distribution over its allowed moves instead, and is counted.
use std::sync::atomic::{AtomicU64, Ordering};

use crate::action::NUM_ACTIONS;

/// Rows whose network outputs were not finite and were answered uniformly over their allowed moves.
static NON_FINITE_ROWS: AtomicU64 = AtomicU64::new(0);

/// How many rows, since the process started, had non-finite outputs (the server exports it as a metric).
pub fn non_finite_rows() -> u64 {
    NON_FINITE_ROWS.load(Ordering::Relaxed)
}

/// Replaces each row of `out` (`n * 10` values) by its distribution over the allowed moves (`mask`,
/// `n * 10`, true = allowed; a row with nothing allowed keeps every move): a softmax, or for a `greedy`
/// head one-hot on the best allowed move (the first of equals).
pub fn distributions(out: &mut [f32], mask: Option<&[bool]>, greedy: bool) {
    for (i, row) in out.chunks_exact_mut(NUM_ACTIONS).enumerate() {
        let mut allowed = [true; NUM_ACTIONS];
        if let Some(m) = mask {
            let m = &m[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
            if m.iter().any(|&a| a) {
                allowed.copy_from_slice(m);
            }
        }
        if row.iter().zip(&allowed).any(|(v, &a)| a && !v.is_finite()) {
            NON_FINITE_ROWS.fetch_add(1, Ordering::Relaxed);
            uniform(row, &allowed);
        } else if greedy {
            one_hot_best(row, &allowed);
        } else {
            softmax(row, &allowed);
        }
    }
}

fn softmax(row: &mut [f32], allowed: &[bool; NUM_ACTIONS]) {
    let top = row
        .iter()
        .zip(allowed)
        .filter(|(_, &a)| a)
        .map(|(&v, _)| v)
        .fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for (v, &a) in row.iter_mut().zip(allowed) {
        *v = if a { (*v - top).exp() } else { 0.0 };
        sum += *v;
    }
    row.iter_mut().for_each(|v| *v /= sum);
}

fn uniform(row: &mut [f32], allowed: &[bool; NUM_ACTIONS]) {
    let n = allowed.iter().filter(|&&a| a).count() as f32;
    for (v, &a) in row.iter_mut().zip(allowed) {
        *v = if a { 1.0 / n } else { 0.0 };
    }
}

fn one_hot_best(row: &mut [f32], allowed: &[bool; NUM_ACTIONS]) {
    let best = (0..NUM_ACTIONS)
        .filter(|&j| allowed[j])
        .fold(None, |best: Option<usize>, j| match best {
            Some(b) if row[b] >= row[j] => Some(b),
            _ => Some(j),
        })
        .expect("a row allows at least one move");
    row.iter_mut()
        .enumerate()
        .for_each(|(j, v)| *v = (j == best) as u8 as f32);
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    fn row(v: &[f32]) -> Vec<f32> {
        let mut r = vec![0.0; NUM_ACTIONS];
        r[..v.len()].copy_from_slice(v);
        r
    }

    #[test]
    fn masking_zeroes_forbidden_moves() {
        let mut allowed = [true; 10];
        allowed[2] = false;
        let mut p = row(&[1.0, 2.0, 3.0]);
        distributions(&mut p, Some(&allowed), false);
        // Bit-exact by promise: a masked move gets exactly zero mass, not a rounded one.
        assert_eq!(p[2], 0.0);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let mut g = row(&[1.0, 2.0, 3.0]);
        distributions(&mut g, Some(&allowed), true);
        assert_eq!(g, row(&[0.0, 1.0]));
        // Nothing allowed: the unmasked distribution rather than NaN.
        let mut none = row(&[1.0, 2.0, 3.0]);
        distributions(&mut none, Some(&[false; 10]), false);
        assert!((none.iter().sum::<f32>() - 1.0).abs() < 1e-6 && none[2] > none[1]);
        // Ties: the first of equals.
        let mut tie = row(&[5.0, 5.0]);
        distributions(&mut tie, None, true);
        assert_eq!(tie, row(&[1.0]));
    }

    #[test]
    fn non_finite_outputs_give_the_uniform_distribution_over_allowed_moves() {
        let mut allowed = [true; 10];
        allowed[0] = false;
        allowed[9] = false;
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for greedy in [false, true] {
                let before = non_finite_rows();
                let mut p = row(&[1.0, bad, 3.0]);
                distributions(&mut p, Some(&allowed), greedy);
                // Bit-exact by promise: masked moves get exactly zero, the others exactly 1/8 (pure Rust).
                assert_eq!(p[0], 0.0);
                assert_eq!(p[9], 0.0);
                assert!(p[1..9].iter().all(|&v| v == 0.125), "{p:?}");
                assert!(non_finite_rows() > before);
            }
        }
        // A non-finite output on a masked move does not matter: it gets 0 and the rest a softmax.
        let mut p = row(&[f32::NAN, 1.0, 2.0]);
        distributions(&mut p, Some(&allowed), false);
        // Bit-exact by promise: a masked move gets exactly zero mass, not a rounded one.
        assert_eq!(p[0], 0.0);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6 && p[2] > p[1]);
    }

    #[test]
    fn softmax_matches_libtorch() {
        let x = Tensor::randn([64, 10], (Kind::Float, tch::Device::Cpu)) * 4.0;
        let want: Vec<f32> = Vec::try_from(&x.softmax(-1, Kind::Float).reshape([-1])).unwrap();
        let mut got: Vec<f32> = Vec::try_from(&x.reshape([-1])).unwrap();
        distributions(&mut got, None, false);
        crate::testing::assert_close(&got, &want, "the host softmax vs libtorch's");
    }
}
