apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mgcn
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: mgcn}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 60}   # latency rises past ~60% of the cores (docs/performance.md)
