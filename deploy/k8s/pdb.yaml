apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: cac-server
spec:
  minAvailable: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: cac-server
