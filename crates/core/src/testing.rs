//! Float comparison for tests: the one tolerance within which libtorch results from different CPUs, batch rows
//! or code paths count as equal.
//!
//! libtorch picks its SIMD kernels by CPU (AVX2 on one machine, AVX-512 on the next) and blocks its reductions
//! by batch size, so the same network on the same input gives numbers that differ in the last bits from one
//! CPU, one batch row or one form (libtorch's, the host forward's gemm) to the next. A test that compares such
//! floats does it here, within [`FLOAT_TOLERANCE`] (relative) and [`FLOAT_ABSOLUTE_TOLERANCE`] (near zero).
//!
//! Exact comparisons stay where bit-exactness is itself the promise under test (a resumed training run
//! reproduces the uninterrupted one's bytes on the same machine; the same request answered twice by the same
//! code path gives the same answer; a value stored and read back; deterministic pure-Rust arithmetic), and
//! carry a `// Bit-exact by promise: ...` comment saying so.
//!
//! Available to every crate's tests: to this crate's own under `cfg(test)`, to the other crates' and the root
//! package's through the `fixtures` feature of their `cac-core` dev-dependency.

/// Relative tolerance of [`close`]. One last-bit difference of an f32 is 2^-24 to 2^-23 (6e-8 to 1.2e-7) of
/// the value; a dot product or softmax reduced in another order (another SIMD width, another blocking for
/// another batch size, the host gemm instead of libtorch's) adds a few such ulps per reduction, a few layers
/// and a softmax compound them to around 1e-6. 1e-5 leaves an order of magnitude above that and stays far
/// below what a test means to detect (other weights, another history, a bug move probabilities by 1e-3 and
/// more).
pub const FLOAT_TOLERANCE: f32 = 1e-5;

/// Absolute floor of [`close`], for values at or near zero (an unlikely move's probability, a sum whose terms
/// cancel) where a relative bound means nothing: a reduction's rounding error scales with its terms, not with
/// its result.
pub const FLOAT_ABSOLUTE_TOLERANCE: f32 = 1e-6;

/// Whether `a` and `b` are equal up to [`FLOAT_ABSOLUTE_TOLERANCE`] + [`FLOAT_TOLERANCE`] x the larger
/// magnitude. NaN is close to nothing (not even NaN: a test that meets one has found a bug); an infinity only to
/// the same infinity.
pub fn close(a: f32, b: f32) -> bool {
    if !(a.is_finite() && b.is_finite()) {
        return a == b;
    }
    (a - b).abs() <= FLOAT_ABSOLUTE_TOLERANCE + FLOAT_TOLERANCE * a.abs().max(b.abs())
}

/// Asserts that `a` and `b` have the same length and are [`close`] at every index; the panic names `what`,
/// the first index that is not, and both values there.
#[track_caller]
pub fn assert_close(a: &[f32], b: &[f32], what: &str) {
    same_length(a, b, what);
    let apart = a
        .iter()
        .zip(b)
        .enumerate()
        .find(|(_, (x, y))| !close(**x, **y));
    if let Some((i, (x, y))) = apart {
        let by = (x - y).abs();
        panic!(
            "{what}: index {i}: {x:?} vs {y:?} differ by {by:e}, beyond {}{}",
            tolerance(),
            shown(a, b)
        );
    }
}

/// Asserts that `a` and `b` have the same length and differ somewhere by more than [`close`] allows: they are
/// different results, not one result rounded two ways.
#[track_caller]
pub fn assert_not_close(a: &[f32], b: &[f32], what: &str) {
    same_length(a, b, what);
    if a.iter().zip(b).all(|(x, y)| close(*x, *y)) {
        panic!("{what}: equal within {}{}", tolerance(), shown(a, b));
    }
}

#[track_caller]
fn same_length(a: &[f32], b: &[f32], what: &str) {
    assert!(
        a.len() == b.len(),
        "{what}: lengths differ ({} vs {})",
        a.len(),
        b.len()
    );
}

/// The tolerance, as the panic messages state it.
fn tolerance() -> String {
    format!("the test tolerance ({FLOAT_ABSOLUTE_TOLERANCE:e} + {FLOAT_TOLERANCE:e} relative)")
}

/// Both slices for a panic message, when they are short enough to read.
fn shown(a: &[f32], b: &[f32]) -> String {
    if a.len() <= 64 {
        format!("\n  left:  {a:?}\n  right: {b:?}")
    } else {
        String::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_bit_differences_are_close() {
        // The two rows of one libtorch batch on an AMD EPYC (issue 27).
        assert!(close(0.09044765, 0.09044764));
        for x in [1.0f32, 0.1, 3.5e-3, 42.0, 1e6, -7.25] {
            let next = f32::from_bits(x.to_bits() + 1);
            let a_few_ulps = f32::from_bits(x.to_bits() + 8);
            assert!(close(x, next) && close(next, x), "{x}");
            assert!(close(x, a_few_ulps), "{x}");
        }
        // 5e-6 relative at a large magnitude.
        assert!(close(1e6, 1e6 + 5.0));
    }

    #[test]
    fn real_differences_are_not_close() {
        assert!(!close(0.1, 0.1001));
        assert!(!close(1.0, 1.0 + 1e-4));
        assert!(!close(1e6, 1e6 + 64.0));
        assert!(!close(0.5, -0.5));
    }

    #[test]
    fn near_zero_the_absolute_floor_applies() {
        assert!(close(0.0, 5e-7) && close(-5e-7, 5e-7 * 0.9));
        assert!(close(0.0, -0.0));
        assert!(!close(0.0, 3e-6));
    }

    #[test]
    fn nan_is_close_to_nothing_and_infinities_only_to_themselves() {
        assert!(!close(f32::NAN, f32::NAN) && !close(f32::NAN, 0.0) && !close(1.0, f32::NAN));
        assert!(close(f32::INFINITY, f32::INFINITY));
        assert!(close(f32::NEG_INFINITY, f32::NEG_INFINITY));
        assert!(!close(f32::INFINITY, f32::MAX) && !close(f32::MAX, f32::INFINITY));
        assert!(!close(f32::INFINITY, f32::NEG_INFINITY));
    }

    #[test]
    fn assert_close_passes_slices_equal_within_the_tolerance() {
        assert_close(&[0.09044765, 0.5, 0.0], &[0.09044764, 0.5, 1e-7], "rows");
        assert_close(&[], &[], "empty");
    }

    #[test]
    #[should_panic(expected = "rows: index 1: 0.5 vs 0.6")]
    fn assert_close_names_the_first_index_and_both_values() {
        assert_close(&[0.1, 0.5, 0.7], &[0.1, 0.6, 0.9], "rows");
    }

    #[test]
    #[should_panic(expected = "rows: lengths differ (2 vs 3)")]
    fn assert_close_refuses_slices_of_different_lengths() {
        assert_close(&[0.1, 0.5], &[0.1, 0.5, 0.7], "rows");
    }

    #[test]
    fn assert_not_close_passes_slices_that_differ_somewhere() {
        assert_not_close(&[0.1, 0.5, 0.4], &[0.1, 0.45, 0.45], "histories");
    }

    #[test]
    #[should_panic(expected = "histories: equal within the test tolerance")]
    fn assert_not_close_refuses_slices_equal_within_the_tolerance() {
        assert_not_close(&[0.09044765, 0.5], &[0.09044764, 0.5], "histories");
    }
}
