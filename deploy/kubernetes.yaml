# The pose service on Kubernetes: 3 replicas behind one Service.
#
#   kubectl apply -f deploy/kubernetes.yaml
#
# Replace the image with the one you pushed (built from the project's Dockerfile). Each pod runs
# one server process; scale with `replicas` (or a HorizontalPodAutoscaler on CPU) rather than
# `--workers`, so the scheduler spreads the load. Every request and every WebSocket connection
# is independent of the others: no session affinity is needed.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: iik-pose
  labels: {app.kubernetes.io/name: iik-pose}
spec:
  replicas: 3
  selector:
    matchLabels: {app.kubernetes.io/name: iik-pose}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: iik-pose}
      # GET /metrics: Prometheus text (one process per pod, so one scrape sees it all).
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "8000", prometheus.io/path: /metrics}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      # Longer than the preStop pause (5 s) plus IIK_SHUTDOWN_TIMEOUT (10 s): in-flight
      # requests finish or are cut off first.
      terminationGracePeriodSeconds: 30
      containers:
        - name: iik
          image: iik:0.1.0  # your registry's copy of the image
          imagePullPolicy: IfNotPresent
          # The server listens on 8000 (IIK_PORT in the image). There is deliberately no `ports:`
          # list: in Kubernetes it only documents the port (the Service and the probes below
          # name 8000 themselves), while `podman kube play` publishes every listed containerPort
          # on the host, where three replicas cannot all bind it.
          env:
            - {name: IIK_LOG_LEVEL, value: info}
            - {name: IIK_LOG_FORMAT, value: json}  # one JSON object per line, for the log collector
            # - {name: IIK_CORS_ORIGINS, value: "https://your-web-client.example"}
          resources:
            requests: {cpu: 500m, memory: 384Mi}
            limits: {cpu: "1", memory: 768Mi}
          # A terminating pod leaves the Service's endpoints while it is already being stopped;
          # for those few seconds new connections could still be routed to it. Keep serving
          # through them, then SIGTERM: the server answers what is in flight, closes each
          # WebSocket with 1012 and exits, and the rigs reconnect to the other replicas.
          lifecycle:
            preStop:
              exec: {command: [sleep, "5"]}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          # The models are loaded and the kernels warmed up before the port opens; on a node
          # whose CPU differs from the build machine's, numba recompiles once (~30 s).
          startupProbe:
            httpGet: {path: /healthz, port: 8000}
            periodSeconds: 2
            failureThreshold: 60
          # Ready once a model is loaded (503 with none); alive while the process answers.
          readinessProbe:
            httpGet: {path: /readyz, port: 8000}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: 8000}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
---
apiVersion: v1
kind: Service
metadata:
  name: iik-pose
  labels: {app.kubernetes.io/name: iik-pose}
spec:
  # ClusterIP for callers inside the cluster; use LoadBalancer (or an Ingress) to expose it.
  type: ClusterIP
  selector: {app.kubernetes.io/name: iik-pose}
  ports:
    - {name: http, port: 80, targetPort: 8000}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: iik-pose
spec:
  minAvailable: 2
  selector:
    matchLabels: {app.kubernetes.io/name: iik-pose}
