# The server's flags, as the environment variables `cac-server --help` lists.
apiVersion: v1
kind: ConfigMap
metadata:
  name: cac-server
data:
  CAC_HTTP_ADDR: "0.0.0.0:8080"
  CAC_GRPC_ADDR: "0.0.0.0:50051"
  # The admin listener binds every interface inside the pod; the NetworkPolicy lets only this namespace in.
  CAC_ADMIN_ADDR: "0.0.0.0:9090"
  CAC_MODEL: "/srv/cac/models/default"
  # Versions the fleet deploys are written here (an emptyDir: the root file system is read-only).
  CAC_MODEL_DIR: "/srv/cac/fleet-models"
  CAC_DATA_DIR: "/srv/cac/data"
  CAC_SNAPSHOT_FILE: "/srv/cac/data/traffic-snapshot.json"
  CAC_FLEET_POLL_MS: "2000"
  CAC_REFRESH_INTERVAL_MS: "1000"
  CAC_TORCH_THREADS: "1"
  # Shutdown: readiness turns false and the server keeps answering for the drain window, then in-flight
  # requests get the grace period. terminationGracePeriodSeconds covers preStop + drain + grace.
  CAC_SHUTDOWN_DRAIN_SECS: "5"
  CAC_SHUTDOWN_GRACE_SECS: "10"
  CAC_LOG_JSON: "true"
