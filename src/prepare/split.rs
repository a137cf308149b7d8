//! The seeded train/validation/test split by trajectory.
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::dataset::{SplitFractions, SPLIT_TEST, SPLIT_TRAIN, SPLIT_VALIDATION};

/// Split labels for `m` trajectories: a seeded shuffle, then the first `train` share, the next `validation`
/// share, the rest test.
pub fn split(m: usize, f: &SplitFractions, seed: u64) -> Vec<u8> {
    let mut order: Vec<usize> = (0..m).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_train = (m as f64 * f.train).round() as usize;
    let n_val = ((m as f64 * f.validation).round() as usize).min(m - n_train.min(m));
    let mut out = vec![SPLIT_TEST; m];
    for (rank, &i) in order.iter().enumerate() {
        out[i] = if rank < n_train {
            SPLIT_TRAIN
        } else if rank < n_train + n_val {
            SPLIT_VALIDATION
        } else {
            SPLIT_TEST
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reproducible_and_sized() {
        let f = SplitFractions::default();
        let a = split(1000, &f, 7);
        assert_eq!(a, split(1000, &f, 7));
        assert_ne!(a, split(1000, &f, 8));
        let count = |k| a.iter().filter(|&&s| s == k).count();
        assert_eq!(
            (
                count(SPLIT_TRAIN),
                count(SPLIT_VALIDATION),
                count(SPLIT_TEST)
            ),
            (800, 100, 100)
        );
    }
}
