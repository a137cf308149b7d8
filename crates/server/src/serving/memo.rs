//! The forward pass's memo: a one-state distribution by its exact input (the model's generation, the raw
//! feature row's bits, the mask). Features depend on the cell, the time and the snapshot, never on the
//! vehicle, so the vehicles of one cell asking in one slot send the same row, and the answer is the same
//! function of the same bits: a hit returns what the forward pass would (bit for bit), without it. Bounded
//! (`--forward-memo-entries`, S3-FIFO eviction by `quick_cache`); a swap's new generation simply misses.
use quick_cache::sync::Cache;

use cac_core::action::NUM_ACTIONS;

#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct Key {
    generation: u64,
    /// The mask as bits (bit i: action i allowed), or `u16::MAX` for no mask.
    mask: u16,
    features: Box<[u32]>,
}

impl Key {
    fn of(generation: u64, features: &[f32], mask: Option<&[bool; NUM_ACTIONS]>) -> Key {
        let mask = mask.map_or(u16::MAX, |m| {
            m.iter()
                .enumerate()
                .fold(0u16, |bits, (i, &ok)| bits | (u16::from(ok) << i))
        });
        Key {
            generation,
            mask,
            features: features.iter().map(|v| v.to_bits()).collect(),
        }
    }
}

pub struct ForwardMemo {
    cache: Option<Cache<Key, [f32; NUM_ACTIONS]>>,
}

impl ForwardMemo {
    /// A memo of at most `entries` rows (0: none, every state runs the forward pass).
    pub fn new(entries: usize) -> ForwardMemo {
        ForwardMemo {
            cache: (entries > 0).then(|| Cache::new(entries)),
        }
    }

    /// The distribution of this exact input, computed by `forward` unless it is held.
    pub fn get_or_compute(
        &self,
        generation: u64,
        features: &[f32],
        mask: Option<&[bool; NUM_ACTIONS]>,
        forward: impl FnOnce() -> [f32; NUM_ACTIONS],
    ) -> [f32; NUM_ACTIONS] {
        let Some(cache) = &self.cache else {
            return forward();
        };
        let key = Key::of(generation, features, mask);
        if let Some(probs) = cache.get(&key) {
            crate::ops::metrics::forward_memo(true);
            return probs;
        }
        crate::ops::metrics::forward_memo(false);
        let probs = forward();
        cache.insert(key, probs);
        probs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hit_is_the_computed_answer_and_any_bit_of_the_input_or_model_misses() {
        let memo = ForwardMemo::new(16);
        let row = vec![0.5f32, -1.0, 3.25];
        let mut mask = [true; NUM_ACTIONS];
        let mut calls = 0;
        let mut ask = |generation, row: &[f32], mask: Option<&[bool; NUM_ACTIONS]>, v: f32| {
            memo.get_or_compute(generation, row, mask, || {
                calls += 1;
                [v; NUM_ACTIONS]
            })
        };
        assert_eq!(ask(1, &row, Some(&mask), 0.1), [0.1; NUM_ACTIONS]);
        assert_eq!(ask(1, &row, Some(&mask), 0.9), [0.1; NUM_ACTIONS], "held");
        let mut other = row.clone();
        other[2] = f32::from_bits(other[2].to_bits() + 1);
        assert_eq!(
            ask(1, &other, Some(&mask), 0.2)[0],
            0.2,
            "one bit of a feature"
        );
        assert_eq!(ask(2, &row, Some(&mask), 0.3)[0], 0.3, "another model");
        assert_eq!(ask(1, &row, None, 0.4)[0], 0.4, "no mask");
        mask[3] = false;
        assert_eq!(ask(1, &row, Some(&mask), 0.5)[0], 0.5, "another mask");
        assert_eq!(calls, 5);
        let off = ForwardMemo::new(0);
        let mut runs = 0;
        for _ in 0..2 {
            off.get_or_compute(1, &row, None, || {
                runs += 1;
                [0.0; NUM_ACTIONS]
            });
        }
        assert_eq!(runs, 2, "a memo of 0 entries computes every time");
    }
}
