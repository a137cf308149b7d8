# Vehicles and gateways reach HTTP and gRPC here (put an Ingress or a LoadBalancer in front as your cluster
# does); gRPC clients should balance per request (a headless service or an L7 proxy), not per connection.
apiVersion: v1
kind: Service
metadata:
  name: cac-server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: cac-server
  ports:
    - name: http
      port: 80
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
---
# The admin listener, for operators and jobs inside the namespace only (see networkpolicy.yaml).
apiVersion: v1
kind: Service
metadata:
  name: cac-server-admin
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: cac-server
  ports:
    - name: admin
      port: 9090
      targetPort: admin
