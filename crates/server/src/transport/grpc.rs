//! gRPC adapter (tonic) for `cac.v1.PolicyService`: protobuf in, core call, protobuf out. Health and
//! reflection are added by [`crate::server`], and every call is counted and timed by [`crate::transport::grpc_metrics`].
use std::num::NonZeroU32;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use chrono::{DateTime, Utc};
use futures::StreamExt;
use governor::{DefaultDirectRateLimiter, Quota, RateLimiter};
use tokio::sync::watch;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::ops::metrics;
use crate::ops::shutdown;
use crate::proto as pb;
use crate::serving::core::{
    Decision, ObservationInput, OutcomeInput, PolicyCore, ServeError, StateQuery,
};
use crate::serving::ingest::{EventInput, IngestPermit};
use crate::serving::outcomes::OutcomeKind;

/// Messages of one stream in progress at once (their replies still leave in order).
pub const STREAM_PIPELINE: usize = 16;

pub struct PolicyGrpc {
    core: Arc<PolicyCore>,
    shutdown: watch::Receiver<bool>,
    /// Each stream's message budget (messages per second, burst the same); `None`: no budget.
    stream_quota: Option<Quota>,
}

impl PolicyGrpc {
    /// `stream_message_rate`: messages per second one stream may send; 0 = no budget.
    pub fn new(
        core: Arc<PolicyCore>,
        shutdown: watch::Receiver<bool>,
        stream_message_rate: u32,
    ) -> PolicyGrpc {
        PolicyGrpc {
            core,
            shutdown,
            stream_quota: NonZeroU32::new(stream_message_rate).map(Quota::per_second),
        }
    }

    /// The ingest credential of a write request (`authorization` metadata), checked.
    fn ingest_permit<T>(&self, request: &Request<T>) -> Result<IngestPermit, Status> {
        let authorization = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        self.core
            .authenticate_ingest(authorization)
            .map_err(|e| status_of(&e))
    }
}

pub fn status_of(e: &ServeError) -> Status {
    match e {
        ServeError::BadInput { field, message } | ServeError::TooLarge { field, message } => {
            let mut s = Status::invalid_argument(format!("{field}: {message}"));
            if let Ok(v) = field.parse() {
                s.metadata_mut().insert("x-field", v);
            }
            s
        }
        ServeError::Overloaded | ServeError::RateLimited(_) => {
            let mut s = Status::resource_exhausted(e.to_string());
            s.metadata_mut().insert("retry-after", "1".parse().unwrap());
            s
        }
        ServeError::Unauthenticated(why) => why.status(),
        ServeError::Forbidden(m) => Status::permission_denied(m.clone()),
        ServeError::Timeout => Status::deadline_exceeded(e.to_string()),
        ServeError::Unavailable(m) => Status::unavailable(m.clone()),
    }
}

pub fn query_of(m: &pb::ActionRequest) -> Result<StateQuery, ServeError> {
    let time = if !m.timestamp_rfc3339.is_empty() {
        DateTime::parse_from_rfc3339(&m.timestamp_rfc3339)
            .map(|d| d.with_timezone(&Utc))
            .map_err(|e| ServeError::bad("timestamp_rfc3339", format!("not RFC 3339: {e}")))?
    } else if m.unix_seconds != 0 {
        crate::serving::core::time_of_unix("unix_seconds", m.unix_seconds)?
    } else {
        return Err(ServeError::bad(
            "unix_seconds",
            "either unix_seconds or timestamp_rfc3339 must be set",
        ));
    };
    Ok(StateQuery {
        lat: m.lat,
        lng: m.lng,
        time,
        sample: m.sample,
        seed: m.seed,
        vehicle_id: (!m.vehicle_id.is_empty()).then(|| m.vehicle_id.clone()),
    })
}

pub fn response_of(request_id: String, d: Decision) -> pb::ActionResponse {
    pb::ActionResponse {
        request_id,
        model_version: d.model_version,
        cell: d.cell as i32,
        row: d.row,
        col: d.col,
        slot: d.slot,
        day: d.day,
        actions: d
            .actions
            .iter()
            .enumerate()
            .map(|(i, a)| pb::ActionProb {
                action: i as u32,
                name: a.action.to_string(),
                prob: a.prob,
                target_cell: a.target_cell.map_or(-1, |c| c as i32),
                masked: a.masked,
            })
            .collect(),
        sampled_action: d.sampled_action.map(|a| a.index() as u32),
        features: Some(pb::FeatureReport {
            missing: d.features.missing,
            stale: d.features.stale,
            source: d.features.source.as_str().to_string(),
        }),
    }
}

/// The observations of an ingest request, or which one is wrong.
pub fn observations_of(
    req: &pb::IngestTrafficRequest,
) -> Result<Vec<ObservationInput>, ServeError> {
    req.observations
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let event_time = crate::serving::core::time_of_unix(
                &format!("observations[{i}].event_unix_seconds"),
                o.event_unix_seconds,
            )?;
            Ok(ObservationInput {
                row: o.row as i64,
                col: o.col as i64,
                event_time,
                values: [o.demand, o.volume, o.speed_kmh, o.wait_minutes].map(|v| v.map(f64::from)),
            })
        })
        .collect()
}

pub fn events_of(req: &pb::IngestTrafficRequest) -> Result<Vec<EventInput>, ServeError> {
    use cac_core::live::EventKind;
    req.events
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let at = |f: &str| format!("events[{i}].{f}");
            let kind = match pb::LiveEventKind::try_from(e.kind) {
                Ok(pb::LiveEventKind::Pickup) => EventKind::Pickup,
                Ok(pb::LiveEventKind::Dropoff) => EventKind::Dropoff,
                Ok(pb::LiveEventKind::Vacant) => EventKind::Vacant,
                _ => return Err(ServeError::bad(at("kind"), "kind must be set")),
            };
            let event_time = chrono::DateTime::from_timestamp_millis(e.event_unix_millis)
                .ok_or_else(|| ServeError::bad(at("event_unix_millis"), "not a valid time"))?;
            Ok(EventInput {
                kind,
                row: e.row as i64,
                col: e.col as i64,
                event_time,
                vehicle_id: (!e.vehicle_id.is_empty()).then(|| e.vehicle_id.clone()),
            })
        })
        .collect()
}

pub fn outcomes_of(req: &pb::ReportOutcomesRequest) -> Result<Vec<OutcomeInput>, ServeError> {
    req.outcomes
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let at = |f: &str| format!("outcomes[{i}].{f}");
            let kind = OutcomeKind::of_proto(o.kind)
                .ok_or_else(|| ServeError::bad(at("kind"), "kind must be set"))?;
            let occurred_at = crate::serving::core::time_of_unix(
                &at("occurred_unix_seconds"),
                o.occurred_unix_seconds,
            )?;
            Ok(OutcomeInput {
                vehicle_id: o.vehicle_id.clone(),
                kind,
                occurred_at,
                row: o.row.map(i64::from),
                col: o.col.map(i64::from),
                fare: o.fare,
                request_id: o.request_id.clone(),
            })
        })
        .collect()
}

async fn one(core: &PolicyCore, m: &pb::ActionRequest) -> Result<Decision, ServeError> {
    core.decide(&query_of(m)?, &m.request_id).await
}

/// The message with a request id: its own, or a fresh v4 UUID when it has none (as HTTP answers a request
/// without `x-request-id`). The decision log is keyed by it, and outcomes are joined to it: a fleet's
/// messages without ids must not all be one decision.
fn identified(mut m: pb::ActionRequest) -> pb::ActionRequest {
    if m.request_id.is_empty() {
        m.request_id = uuid::Uuid::new_v4().to_string();
    }
    m
}

fn stream_reply(res: Result<Decision, ServeError>, request_id: String) -> pb::StreamActionReply {
    let reply = match res {
        Ok(d) => pb::stream_action_reply::Reply::Action(response_of(request_id, d)),
        Err(e) => {
            let status = status_of(&e);
            pb::stream_action_reply::Reply::Error(pb::StreamError {
                request_id,
                code: metrics::grpc_code_name(status.code()).to_string(),
                message: e.to_string(),
                field: e.field().unwrap_or("").to_string(),
            })
        }
    };
    pb::StreamActionReply { reply: Some(reply) }
}

type ReplyStream =
    Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::StreamActionReply, Status>> + Send>>;

#[tonic::async_trait]
impl pb::policy_service_server::PolicyService for PolicyGrpc {
    async fn get_action(
        &self,
        request: Request<pb::ActionRequest>,
    ) -> Result<Response<pb::ActionResponse>, Status> {
        let m = identified(request.into_inner());
        one(&self.core, &m)
            .await
            .map(|d| Response::new(response_of(m.request_id.clone(), d)))
            .map_err(|e| status_of(&e))
    }

    type StreamActionsStream = ReplyStream;

    /// One reply per message, in order; a bad message gets a `StreamError` and the stream goes on. Up to
    /// [`STREAM_PIPELINE`] messages of a stream are worked on at once (so one vehicle's states can share a
    /// batch); replies are produced only as fast as the client reads them, so a slow reader slows its sender.
    /// A stream over its message budget is paced, never refused: its next message waits until the budget
    /// refills, and while [`STREAM_PIPELINE`] messages wait the stream is not read, so HTTP/2 flow control
    /// slows the sender (`cac_grpc_stream_paced_total` counts the waits). Each stream has its own budget, so a
    /// flooding stream waits on its own and leaves inference to the others.
    /// On shutdown no new message is read, and those in progress are answered before the stream ends.
    async fn stream_actions(
        &self,
        request: Request<Streaming<pb::ActionRequest>>,
    ) -> Result<Response<Self::StreamActionsStream>, Status> {
        let core = self.core.clone();
        let budget: Option<Arc<DefaultDirectRateLimiter>> =
            self.stream_quota.map(|q| Arc::new(RateLimiter::direct(q)));
        let mut stop = self.shutdown.clone();
        let stopped = async move { shutdown::wait(&mut stop).await };
        let replies = request
            .into_inner()
            .take_until(stopped)
            .map(move |next| {
                let core = core.clone();
                let budget = budget.clone();
                async move {
                    let m = identified(next?);
                    if let Some(b) = budget.filter(|b| b.check().is_err()) {
                        metrics::stream_paced();
                        b.until_ready().await;
                    }
                    let started = Instant::now();
                    let res = one(&core, &m).await;
                    let code = res
                        .as_ref()
                        .map_or_else(|e| status_of(e).code(), |_| Code::Ok);
                    metrics::stream_message(code, started.elapsed());
                    Ok(stream_reply(res, m.request_id))
                }
            })
            .buffered(STREAM_PIPELINE);
        Ok(Response::new(Box::pin(replies)))
    }

    async fn ingest_traffic(
        &self,
        request: Request<pb::IngestTrafficRequest>,
    ) -> Result<Response<pb::IngestTrafficResponse>, Status> {
        let permit = self.ingest_permit(&request)?;
        let req = request.into_inner();
        let res = match (observations_of(&req), events_of(&req)) {
            (Ok(inputs), Ok(events)) => self.core.ingest(permit, &inputs, &events).await,
            (Err(e), _) | (_, Err(e)) => Err(e),
        };
        res.map(|o| {
            Response::new(pb::IngestTrafficResponse {
                accepted: o.accepted,
                ignored_older: o.ignored_older,
                ignored_expired: o.ignored_expired,
                events_accepted: o.events_accepted,
                events_ignored_duplicate: o.events_ignored_duplicate,
                events_ignored_expired: o.events_ignored_expired,
            })
        })
        .map_err(|e| status_of(&e))
    }

    async fn report_outcomes(
        &self,
        request: Request<pb::ReportOutcomesRequest>,
    ) -> Result<Response<pb::ReportOutcomesResponse>, Status> {
        let permit = self.ingest_permit(&request)?;
        let inputs = outcomes_of(request.get_ref()).map_err(|e| status_of(&e))?;
        let receipt = self
            .core
            .report_outcomes(permit, &inputs)
            .await
            .map_err(|e| status_of(&e))?;
        Ok(Response::new(pb::ReportOutcomesResponse {
            accepted: receipt.accepted,
            ignored_expired: receipt.ignored_expired,
        }))
    }
}

#[cfg(test)]
mod tests {
    use crate::ops::metrics::grpc_code_name;
    use tonic::Code;

    #[test]
    fn code_names_are_grpc_style() {
        assert_eq!(grpc_code_name(Code::InvalidArgument), "INVALID_ARGUMENT");
        assert_eq!(
            grpc_code_name(Code::ResourceExhausted),
            "RESOURCE_EXHAUSTED"
        );
        assert_eq!(grpc_code_name(Code::Ok), "OK");
    }
}
