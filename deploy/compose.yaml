# A fleet on a laptop: PostgreSQL and two cac-server replicas sharing it (`docker compose -f
# deploy/compose.yaml up --build`). Replica 1 answers on :8080 (admin :9090), replica 2 on :8081 (admin
# :9091). Publish the image's model (or any checkpoint folder) into the store and roll it out to both:
#   docker compose -f deploy/compose.yaml exec replica-1 cac-server publish --from /srv/cac/models/default
#   curl -H "Authorization: Bearer $CAC_ADMIN_TOKEN" -X PUT localhost:9090/admin/v1/deployments/default \
#        -d '{"version": "<version>"}' -H 'content-type: application/json'
#   curl -H "Authorization: Bearer $CAC_ADMIN_TOKEN" localhost:9091/admin/v1/fleet
# The tokens and password below are for a laptop only.
x-replica: &replica
  build:
    context: ..
    dockerfile: Dockerfile
  image: cac-server:local
  depends_on:
    postgres:
      condition: service_healthy
  environment: &replica-env
    CAC_DATABASE_URL: postgres://cac:cac-laptop-only@postgres:5432/cac
    CAC_ADMIN_TOKEN: laptop-admin-token-0123456789
    CAC_INGEST_TOKEN: laptop-ingest-token-0123456789
    CAC_ADMIN_ADDR: 0.0.0.0:9090
    CAC_MODEL_DIR: /srv/cac/fleet-models
    CAC_SHUTDOWN_DRAIN_SECS: "2"
  restart: unless-stopped

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: cac
      POSTGRES_PASSWORD: cac-laptop-only
      POSTGRES_DB: cac
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U cac -d cac"]
      interval: 2s
      timeout: 3s
      retries: 30
    volumes:
      - pgdata:/var/lib/postgresql/data

  replica-1:
    <<: *replica
    environment:
      <<: *replica-env
      CAC_REPLICA_ID: replica-1
    ports: ["8080:8080", "50051:50051", "127.0.0.1:9090:9090"]
    volumes:
      - replica-1-models:/srv/cac/fleet-models
      - replica-1-data:/srv/cac/data

  replica-2:
    <<: *replica
    environment:
      <<: *replica-env
      CAC_REPLICA_ID: replica-2
    ports: ["8081:8080", "50052:50051", "127.0.0.1:9091:9090"]
    volumes:
      - replica-2-models:/srv/cac/fleet-models
      - replica-2-data:/srv/cac/data

volumes:
  pgdata:
  replica-1-models:
  replica-1-data:
  replica-2-models:
  replica-2-data:
