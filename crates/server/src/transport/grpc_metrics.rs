//! Per-call gRPC metrics as one tower layer around the tonic server, as `api::RouteTable::tracked` does for
//! HTTP: every call is counted by method and final status code and timed from its request to the end of its
//! response (a stream's last message and trailers). The methods themselves time nothing.
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Instant;

use http_body::{Body, Frame, SizeHint};
use tower::{Layer, Service};

use crate::ops::metrics;

#[derive(Debug, Clone, Copy, Default)]
pub struct GrpcMetricsLayer;

impl<S> Layer<S> for GrpcMetricsLayer {
    type Service = GrpcMetrics<S>;

    fn layer(&self, inner: S) -> GrpcMetrics<S> {
        GrpcMetrics { inner }
    }
}

#[derive(Debug, Clone)]
pub struct GrpcMetrics<S> {
    inner: S,
}

/// The method label of a request path (`/cac.v1.PolicyService/GetAction` -> `GetAction`): a static string
/// for the methods this server serves, so a call allocates no label.
fn method_of(path: &str) -> &'static str {
    const KNOWN: [&str; 8] = [
        "GetAction",
        "StreamActions",
        "IngestTraffic",
        "LoadModel",
        "ListModels",
        "Rollback",
        "Check",
        "Watch",
    ];
    let name = path.rsplit('/').next().unwrap_or("");
    if path.contains("ServerReflection") {
        return "ServerReflectionInfo";
    }
    KNOWN
        .iter()
        .find(|k| **k == name)
        .copied()
        .unwrap_or("other")
}

impl<S, B, RB> Service<http::Request<B>> for GrpcMetrics<S>
where
    S: Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Timed<RB>>;
    type Error = S::Error;
    type Future =
        Pin<Box<dyn std::future::Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let method = method_of(req.uri().path());
        let started = Instant::now();
        let call = self.inner.call(req);
        Box::pin(async move {
            let resp = call.await?;
            // A call that fails before any message answers "trailers-only": its status is in the headers.
            let early = resp.headers().get("grpc-status").map(code_of);
            Ok(resp.map(|body| Timed {
                body,
                call: Some(Call {
                    method,
                    started,
                    early,
                }),
            }))
        })
    }
}

struct Call {
    method: &'static str,
    started: Instant,
    early: Option<tonic::Code>,
}

impl Call {
    fn finish(self, code: tonic::Code) {
        metrics::grpc_request(self.method, code, self.started.elapsed());
    }
}

fn code_of(v: &http::HeaderValue) -> tonic::Code {
    v.to_str()
        .ok()
        .and_then(|s| s.parse::<i32>().ok())
        .map_or(tonic::Code::Unknown, tonic::Code::from_i32)
}

pin_project_lite::pin_project! {
    /// A response body that records its call when it ends: at its trailers, at its end without trailers
    /// (with the status of its headers), or when dropped unfinished (the client went away: CANCELLED).
    pub struct Timed<B> {
        #[pin]
        body: B,
        call: Option<Call>,
    }

    impl<B> PinnedDrop for Timed<B> {
        fn drop(this: Pin<&mut Self>) {
            if let Some(call) = this.project().call.take() {
                let code = call.early.unwrap_or(tonic::Code::Cancelled);
                call.finish(code);
            }
        }
    }
}

impl<B: Body> Body for Timed<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let polled = this.body.poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(status) = frame.trailers_ref().and_then(|t| t.get("grpc-status")) {
                    if let Some(call) = this.call.take() {
                        call.finish(code_of(status));
                    }
                }
            }
            Poll::Ready(Some(Err(_))) => {
                if let Some(call) = this.call.take() {
                    call.finish(tonic::Code::Internal);
                }
            }
            Poll::Ready(None) => {
                if let Some(call) = this.call.take() {
                    let code = call.early.unwrap_or(tonic::Code::Ok);
                    call.finish(code);
                }
            }
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::method_of;

    #[test]
    fn methods_are_labelled_by_their_last_path_segment() {
        assert_eq!(method_of("/cac.v1.PolicyService/GetAction"), "GetAction");
        assert_eq!(
            method_of("/cac.v1.PolicyService/StreamActions"),
            "StreamActions"
        );
        assert_eq!(method_of("/grpc.health.v1.Health/Check"), "Check");
        assert_eq!(
            method_of("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"),
            "ServerReflectionInfo"
        );
        assert_eq!(method_of("/x.Y/Z"), "other");
    }
}
