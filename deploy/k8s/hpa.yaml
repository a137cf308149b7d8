apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: cac-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: cac-server
  minReplicas: 3
  maxReplicas: 12
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 65
