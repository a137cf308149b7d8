//! A client's deadline for its answer: `x-request-deadline`, the unix time in milliseconds after which the
//! answer is of no use to it, on its own clock (hosts kept within a few milliseconds by NTP, or one host).
//! A request that reaches its handler with less than [`MARGIN`] left (it waited in the client, the network
//! or the server's sockets) is refused at once instead of being computed for nobody: past the knee, a
//! request that cannot be answered in time costs a parse, and its connection is free for the next.
use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub const HEADER: &str = "x-request-deadline";
/// The least time left worth starting a request for: about what answering one takes at the knee.
pub const MARGIN: Duration = Duration::from_millis(1);
/// The latest deadline read (the end of year 9999, as for a state's time).
pub const MAX_MS: u64 = 253_402_300_799_999;

/// What a request's deadline says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deadline {
    /// The request carries none.
    Unset,
    /// Time left to answer in.
    Left(Duration),
    /// Too late (by how much, [`MARGIN`] counted in) to be worth answering.
    Passed(Duration),
}

/// Reads the header's value at `now`; `Err` with a message when it is not a unix time in milliseconds.
pub fn read(value: Option<&[u8]>, now: SystemTime) -> Result<Deadline, String> {
    let Some(value) = value else {
        return Ok(Deadline::Unset);
    };
    let ms: u64 = std::str::from_utf8(value)
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .filter(|&ms| ms <= MAX_MS)
        .ok_or_else(|| format!("{HEADER} is the unix time in milliseconds the answer is due by"))?;
    let due = UNIX_EPOCH + Duration::from_millis(ms);
    Ok(match due.duration_since(now + MARGIN) {
        Ok(left) => Deadline::Left(left + MARGIN),
        Err(late) => Deadline::Passed(late.duration()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_deadline_is_unset_left_or_passed_and_nonsense_is_refused() {
        let now = UNIX_EPOCH + Duration::from_millis(1_000_000);
        assert_eq!(read(None, now), Ok(Deadline::Unset));
        assert_eq!(
            read(Some(b"1000050"), now),
            Ok(Deadline::Left(Duration::from_millis(50)))
        );
        // Less than the margin left is as good as passed.
        assert_eq!(
            read(Some(b"1000000"), now),
            Ok(Deadline::Passed(Duration::from_millis(1)))
        );
        assert_eq!(
            read(Some(b" 999990 "), now),
            Ok(Deadline::Passed(Duration::from_millis(11)))
        );
        for bad in [&b"soon"[..], b"-5", b"1.5e6", b"\xff", b"253402300800000"] {
            assert!(read(Some(bad), now).unwrap_err().contains(HEADER));
        }
    }
}
