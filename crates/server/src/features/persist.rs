//! The traffic snapshot on local disk: written atomically (temporary file, fsync, rename, fsync of the folder)
//! every few refreshes, and read at start when the store cannot be reached, so a replica whose database is down
//! starts degraded on its last snapshot instead of refusing to start.
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::features::events::KeptEvents;
use crate::store::{LiveRow, ProfileRow};

/// Bumped when the layout below changes; a file of another format is ignored, except format 1 (before the
/// live events were kept), which reads as a snapshot without events.
const FORMAT: u32 = 2;

/// (row, col, slot, day, [demand, volume, speed, wait]).
type ProfileTuple = (u32, u32, u32, u32, [f32; 4]);
/// (row, col, slot, day, event_time_ms, channels).
type LiveTuple = (u32, u32, u32, u32, i64, [Option<f32>; 4]);

#[derive(Serialize, Deserialize)]
struct OnDisk {
    format: u32,
    profile_version: i64,
    profile: Vec<ProfileTuple>,
    live: Vec<LiveTuple>,
    /// Schema v3's live events (absent in format 1).
    #[serde(default)]
    events: KeptEvents,
}

/// What a snapshot is made of: the profile's version and rows, the live rows and the live events.
pub struct Kept {
    pub profile_version: i64,
    pub profile: Vec<ProfileRow>,
    pub live: Vec<LiveRow>,
    pub events: KeptEvents,
}

/// Writes `kept` to `path` atomically. Non-finite values are left out (JSON has no spelling for them).
pub fn write(path: &Path, kept: &Kept) -> std::io::Result<()> {
    let finite = |v: &f32| v.is_finite();
    let on_disk = OnDisk {
        format: FORMAT,
        profile_version: kept.profile_version,
        profile: kept
            .profile
            .iter()
            .filter(|r| r.traffic.iter().all(finite))
            .map(|r| (r.row, r.col, r.slot, r.day, r.traffic))
            .collect(),
        live: kept
            .live
            .iter()
            .map(|r| {
                let values = r.values.map(|v| v.filter(finite));
                (r.row, r.col, r.slot, r.day, r.event_time_ms, values)
            })
            .collect(),
        events: kept.events.clone(),
    };
    let bytes = serde_json::to_vec(&on_disk).map_err(std::io::Error::other)?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)?;
    let tmp = dir.join(format!(
        ".{}.tmp",
        path.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("snapshot")
    ));
    std::fs::write(&tmp, bytes)?;
    cac_core::files::sync_file(&tmp)?;
    std::fs::rename(&tmp, path)?;
    cac_core::files::sync_dir(&dir)
}

/// What was last written to `path`; None when there is nothing or it cannot be read (said in the log).
pub fn read(path: &Path) -> Option<Kept> {
    let bytes = std::fs::read(path).ok()?;
    let on_disk: OnDisk = serde_json::from_slice(&bytes)
        .inspect_err(
            |e| tracing::warn!(path = %path.display(), error = %e, "unreadable snapshot file"),
        )
        .ok()?;
    if on_disk.format != FORMAT && on_disk.format != 1 {
        tracing::warn!(path = %path.display(), format = on_disk.format, "snapshot file of another format");
        return None;
    }
    let profile: Vec<ProfileRow> = on_disk
        .profile
        .into_iter()
        .map(|(row, col, slot, day, traffic)| ProfileRow {
            row,
            col,
            slot,
            day,
            traffic,
        })
        .collect();
    let live: Vec<LiveRow> = on_disk
        .live
        .into_iter()
        .map(|(row, col, slot, day, event_time_ms, values)| LiveRow {
            row,
            col,
            slot,
            day,
            event_time_ms,
            values,
        })
        .collect();
    Some(Kept {
        profile_version: on_disk.profile_version,
        profile,
        live,
        events: on_disk.events,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_is_kept_round_trips_through_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/snap.json");
        let kept = Kept {
            profile_version: 7,
            profile: vec![ProfileRow {
                row: 3,
                col: 5,
                slot: 100,
                day: 6,
                traffic: [1.0, 2.0, 3.0, 4.0],
            }],
            live: vec![LiveRow {
                row: 3,
                col: 5,
                slot: 100,
                day: 6,
                event_time_ms: 1_000,
                values: [Some(9.0), None, Some(f32::INFINITY), None],
            }],
            events: events_of_one_pickup(),
        };
        write(&path, &kept).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.profile_version, 7);
        // Bit-exact by promise: the snapshot file round-trips each f32 (a non-finite value is dropped, not kept).
        assert_eq!(back.profile, kept.profile);
        assert_eq!(back.live[0].values, [Some(9.0), None, None, None]);
        assert_eq!(back.events, kept.events);
        assert!(read(&dir.path().join("none.json")).is_none());
    }

    fn events_of_one_pickup() -> KeptEvents {
        let mut e = crate::features::events::LiveEvents::default();
        let pickup = crate::store::events::EventRow {
            kind: cac_core::live::EventKind::Pickup,
            row: 3,
            col: 5,
            event_time_ms: 1_000,
            vehicle_id: String::new(),
            slot: 4,
        };
        e.merge(&[(pickup, 1_000)], 60_000);
        e.kept()
    }

    #[test]
    fn a_file_of_format_1_reads_as_a_snapshot_without_events() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.json");
        let old =
            r#"{"format":1,"profile_version":3,"profile":[[1,2,3,4,[1.0,2.0,3.0,4.0]]],"live":[]}"#;
        std::fs::write(&path, old).unwrap();
        let back = read(&path).unwrap();
        assert_eq!((back.profile_version, back.profile.len()), (3, 1));
        assert_eq!(back.events, KeptEvents::default());
        std::fs::write(&path, old.replace("\"format\":1", "\"format\":9")).unwrap();
        assert!(
            read(&path).is_none(),
            "a format this build does not know is ignored"
        );
    }
}
