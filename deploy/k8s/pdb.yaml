apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mgcn
spec:
  minAvailable: 1
  selector:
    matchLabels: {app: mgcn}
