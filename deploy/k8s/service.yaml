apiVersion: v1
kind: Service
metadata:
  name: mgcn
  labels: {app: mgcn}
spec:
  selector: {app: mgcn}
  ports:
    - {name: http, port: 80, targetPort: http}
