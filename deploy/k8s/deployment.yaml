# mgcn-serve replicas; HTTP sessions live in Redis (redis.yaml), so any replica serves any session.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mgcn
  labels: {app: mgcn}
spec:
  replicas: 2
  selector:
    matchLabels: {app: mgcn}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app: mgcn}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: mgcn
          image: mgcn-service:latest
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000}
          env:
            - {name: MGCN_HOST, value: 0.0.0.0}
            - {name: MGCN_SESSION_STORE, value: "redis://mgcn-redis:6379/0"}
            - {name: MGCN_WORKERS, value: "2"}          # one per requested core
            - {name: MGCN_INFERENCE_LANES, value: "1"}  # the CPU limit, not the node's cores, is what a pod has
            - name: MGCN_API_KEY
              valueFrom:
                secretKeyRef: {name: mgcn, key: api-key, optional: true}
          resources:
            requests: {cpu: "2", memory: 512Mi}
            limits: {cpu: "2", memory: 1Gi}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            preStop:   # let the Service stop routing here before SIGTERM starts the drain
              exec: {command: ["sleep", "5"]}
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
