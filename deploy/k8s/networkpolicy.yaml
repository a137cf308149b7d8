# HTTP and gRPC from anywhere the cluster routes; the admin port only from pods of this namespace.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: cac-server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: cac-server
  policyTypes: ["Ingress"]
  ingress:
    - ports:
        - port: http
        - port: grpc
    - from:
        - podSelector: {}
      ports:
        - port: admin
