//! The temporal split: the last `test_days` calendar days of the data are the test split, the
//! `validation_days` before them validation, every earlier day train. Whole days, so that no pickup, traffic
//! observation or trajectory of a test day can reach a table that training or the policy's features read.
//! Unset sizes scale with the log's span ([`default_days`]), so any log `cac-train synth` writes splits.
use crate::dataset::Split;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DaySplit {
    /// First local date (days since 1970-01-01) of the validation and of the test split.
    first_validation: i64,
    first_test: i64,
}

/// The test (and validation) days of a log spanning `span` days when none are given: a quarter of the span,
/// at least 1 and at most a week (a 28-day month: 7 + 7, leaving 14 to train; a 7-day week: 1 + 1).
pub fn default_days(span: i64) -> u32 {
    (span / 4).clamp(1, 7) as u32
}

impl DaySplit {
    /// The split of the calendar ending at the latest of `dates`, each size given or [`default_days`];
    /// refuses one that leaves no train day.
    pub fn new(
        dates: &[i64],
        validation_days: Option<u32>,
        test_days: Option<u32>,
    ) -> Result<DaySplit, String> {
        let (Some(&first), Some(&last)) = (dates.iter().min(), dates.iter().max()) else {
            return Err("the GPS log has no valid rows".into());
        };
        let span = last - first + 1;
        let test_days = test_days.unwrap_or_else(|| default_days(span));
        let validation_days = validation_days.unwrap_or_else(|| default_days(span));
        let first_test = last + 1 - test_days as i64;
        let first_validation = first_test - validation_days as i64;
        if first_validation <= first {
            return Err(format!(
                "the data span {span} days ({} to {}): {validation_days} validation and {test_days} test days \
                 leave none to train on (set --validation-days / --test-days)",
                date_string(first),
                date_string(last)
            ));
        }
        Ok(DaySplit {
            first_validation,
            first_test,
        })
    }

    pub fn of(&self, date: i64) -> Split {
        if date >= self.first_test {
            Split::Test
        } else if date >= self.first_validation {
            Split::Validation
        } else {
            Split::Train
        }
    }
}

/// `YYYY-MM-DD` of a date given as days since 1970-01-01.
pub fn date_string(date: i64) -> String {
    chrono::DateTime::from_timestamp(date * 86_400, 0)
        .map(|t| t.date_naive().to_string())
        .unwrap_or_else(|| format!("day {date}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_days_are_test_then_validation_then_train() {
        // 2016-07-01 .. 2016-07-28 (days 16983 ..= 17010).
        let dates: Vec<i64> = (16_983..=17_010).collect();
        let s = DaySplit::new(&dates, Some(7), Some(7)).unwrap();
        let count = |k| dates.iter().filter(|&&d| s.of(d) == k).count();
        assert_eq!(
            (
                count(Split::Train),
                count(Split::Validation),
                count(Split::Test)
            ),
            (14, 7, 7)
        );
        assert_eq!(s.of(17_010), Split::Test);
        assert_eq!(s.of(17_004), Split::Test);
        assert_eq!(s.of(17_003), Split::Validation);
        assert_eq!(s.of(16_996), Split::Train);
        assert_eq!(date_string(16_983), "2016-07-01");
    }

    #[test]
    fn a_split_without_train_days_is_refused() {
        let dates: Vec<i64> = (0..7).collect();
        let e = DaySplit::new(&dates, Some(2), Some(5)).unwrap_err();
        assert!(e.contains("--test-days"), "{e}");
        assert!(DaySplit::new(&dates, Some(1), Some(5)).is_ok());
        assert!(DaySplit::new(&[], Some(0), Some(0)).is_err());
        // No test or validation days: everything trains (what a tiny pipeline test may want).
        let s = DaySplit::new(&dates, Some(0), Some(0)).unwrap();
        assert!(dates.iter().all(|&d| s.of(d) == Split::Train));
    }

    #[test]
    fn unset_sizes_scale_with_the_span() {
        let split_counts = |days: i64| {
            let dates: Vec<i64> = (0..days).collect();
            let s = DaySplit::new(&dates, None, None).unwrap();
            let count = |k| dates.iter().filter(|&&d| s.of(d) == k).count();
            (
                count(Split::Train),
                count(Split::Validation),
                count(Split::Test),
            )
        };
        // synth's default week, the reproduction's month, a quarter.
        assert_eq!(split_counts(7), (5, 1, 1));
        assert_eq!(split_counts(28), (14, 7, 7));
        assert_eq!(split_counts(90), (76, 7, 7));
        assert_eq!(split_counts(3), (1, 1, 1));
        // One given, the other scaled.
        let dates: Vec<i64> = (0..28).collect();
        let s = DaySplit::new(&dates, Some(0), None).unwrap();
        assert_eq!(dates.iter().filter(|&&d| s.of(d) == Split::Test).count(), 7);
        assert!(DaySplit::new(&[0, 1], None, None).is_err());
    }
}
