//! The hot-swap check: given when each swap was asked for and answered, and each response's send and
//! receive time, every response must name a model that was active at some moment while it was in flight.
//! (Shared by `loadgen swap` and `tests/hot_swap_load.rs`.)

/// One admin load call: the version it activated, and when it was sent and answered (microseconds).
#[derive(Debug, Clone)]
pub struct Swap {
    pub version: String,
    pub sent_us: u64,
    pub done_us: u64,
}

/// One answered request.
#[derive(Debug, Clone)]
pub struct Observed {
    pub sent_us: u64,
    pub received_us: u64,
    pub version: String,
}

/// `Err` names the first response whose model was not active while it was in flight.
pub fn verify(initial: &str, swaps: &[Swap], seen: &[Observed]) -> Result<(), String> {
    // Model k (0 = the initial one) became active no earlier than swap k-1 was sent and stopped being
    // active no later than swap k was answered.
    let periods: Vec<(&str, u64, u64)> = std::iter::once(initial)
        .chain(swaps.iter().map(|s| s.version.as_str()))
        .enumerate()
        .map(|(k, v)| {
            let begin = if k == 0 { 0 } else { swaps[k - 1].sent_us };
            let end = swaps.get(k).map_or(u64::MAX, |s| s.done_us);
            (v, begin, end)
        })
        .collect();
    for o in seen {
        let ok = periods
            .iter()
            .any(|&(v, begin, end)| v == o.version && begin <= o.received_us && o.sent_us <= end);
        if !ok {
            return Err(format!(
                "a response sent at {} us and received at {} us names {}, which was not active then",
                o.sent_us, o.received_us, o.version
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn swap(version: &str, sent_us: u64, done_us: u64) -> Swap {
        Swap {
            version: version.into(),
            sent_us,
            done_us,
        }
    }

    fn seen(sent_us: u64, received_us: u64, version: &str) -> Observed {
        Observed {
            sent_us,
            received_us,
            version: version.into(),
        }
    }

    #[test]
    fn versions_must_be_active_while_in_flight() {
        let swaps = [swap("b", 100, 110), swap("a", 200, 210)];
        let ok = [
            seen(0, 50, "a"),
            seen(105, 106, "a"),
            seen(105, 106, "b"),
            seen(150, 160, "b"),
            seen(190, 220, "b"),
            seen(300, 301, "a"),
        ];
        assert!(verify("a", &swaps, &ok).is_ok());
        assert!(verify("a", &swaps, &[seen(120, 130, "a")]).is_err());
        assert!(verify("a", &swaps, &[seen(220, 230, "b")]).is_err());
        assert!(verify("a", &swaps, &[seen(10, 20, "c")]).is_err());
    }
}
