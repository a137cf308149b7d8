# cac-server on Kubernetes: `kubectl apply -k deploy/k8s` after filling in secret.yaml (or replacing it with
# your secret manager's). PostgreSQL is external: a managed instance or an operator such as CloudNativePG.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: cac
labels:
  - pairs:
      app.kubernetes.io/part-of: cac-serve
resources:
  - namespace.yaml
  - configmap.yaml
  - secret.yaml
  - deployment.yaml
  - service.yaml
  - networkpolicy.yaml
  - hpa.yaml
  - pdb.yaml
