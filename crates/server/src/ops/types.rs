//! Small value types that several server modules share, kept below all of them (no module here imports
//! another server module).
use serde::{Deserialize, Serialize};

/// Where a state's neighbourhood traffic values came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum FeatureSource {
    /// Live observations only.
    Live,
    /// The historical profile only.
    Profile,
    /// Both.
    Mixed,
    /// No data in the neighbourhood.
    None,
}

impl FeatureSource {
    /// In declaration order, so that `source as usize` indexes it.
    pub const ALL: [FeatureSource; 4] = [
        FeatureSource::Live,
        FeatureSource::Profile,
        FeatureSource::Mixed,
        FeatureSource::None,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            FeatureSource::Live => "live",
            FeatureSource::Profile => "profile",
            FeatureSource::Mixed => "mixed",
            FeatureSource::None => "none",
        }
    }
}
