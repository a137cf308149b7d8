//! The temporal split: the last `test_days` calendar days of the data are the test split, the
//! `validation_days` before them validation, every earlier day train. Whole days, so that no pickup, traffic
//! observation or trajectory of a test day can reach a table that training or the policy's features read.
use crate::dataset::Split;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DaySplit {
    /// First local date (days since 1970-01-01) of the validation and of the test split.
    first_validation: i64,
    first_test: i64,
}

impl DaySplit {
    /// The split of the calendar ending at the latest of `dates`; refuses one that leaves no train day.
    pub fn new(dates: &[i64], validation_days: u32, test_days: u32) -> Result<DaySplit, String> {
        let (Some(&first), Some(&last)) = (dates.iter().min(), dates.iter().max()) else {
            return Err("the GPS log has no valid rows".into());
        };
        let first_test = last + 1 - test_days as i64;
        let first_validation = first_test - validation_days as i64;
        if first_validation <= first {
            return Err(format!(
                "the data span {} days ({} to {}): {validation_days} validation and {test_days} test days \
                 leave none to train on (set --validation-days / --test-days)",
                last - first + 1,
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
        let s = DaySplit::new(&dates, 7, 7).unwrap();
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
        let e = DaySplit::new(&dates, 2, 5).unwrap_err();
        assert!(e.contains("--test-days"), "{e}");
        assert!(DaySplit::new(&dates, 1, 5).is_ok());
        assert!(DaySplit::new(&[], 0, 0).is_err());
        // No test or validation days: everything trains (what a tiny pipeline test may want).
        let s = DaySplit::new(&dates, 0, 0).unwrap();
        assert!(dates.iter().all(|&d| s.of(d) == Split::Train));
    }
}
