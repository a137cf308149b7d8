# The one Secret to fill in before applying (or create it with `kubectl create secret generic cac-server
# --from-literal=...` and drop this file from kustomization.yaml). Never commit real values.
apiVersion: v1
kind: Secret
metadata:
  name: cac-server
type: Opaque
stringData:
  # postgres://USER:PASSWORD@HOST:5432/DB?sslmode=require (a managed instance, or CloudNativePG's
  # <cluster>-app secret's `uri`).
  CAC_DATABASE_URL: "postgres://cac:CHANGE-ME@postgres.example.internal:5432/cac?sslmode=require"
  # At least 16 characters each; generate with `openssl rand -hex 24`.
  CAC_ADMIN_TOKEN: "CHANGE-ME-admin-token-000000000000"
  CAC_INGEST_TOKEN: "CHANGE-ME-ingest-token-00000000000"
