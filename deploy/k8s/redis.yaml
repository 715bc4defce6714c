# The session store the replicas share. One small Redis without persistence: sessions are short-lived
# windows of poses, and a lost Redis costs open HTTP sessions only (the service answers 503 for them and
# keeps serving stateless predictions and streams). Use a managed or replicated Redis where that matters.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mgcn-redis
  labels: {app: mgcn-redis}
spec:
  replicas: 1
  selector:
    matchLabels: {app: mgcn-redis}
  template:
    metadata:
      labels: {app: mgcn-redis}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: redis
          image: redis:7-alpine
          args: ["--save", "", "--appendonly", "no"]
          ports:
            - {name: redis, containerPort: 6379}
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {cpu: "1", memory: 512Mi}
          readinessProbe:
            exec: {command: ["redis-cli", "ping"]}
            periodSeconds: 5
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
---
apiVersion: v1
kind: Service
metadata:
  name: mgcn-redis
spec:
  selector: {app: mgcn-redis}
  ports:
    - {name: redis, port: 6379, targetPort: redis}
