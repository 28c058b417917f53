apiVersion: apps/v1
kind: Deployment
metadata:
  name: air2
  labels:
    app.kubernetes.io/name: air2
    app.kubernetes.io/component: server
spec:
  # The HorizontalPodAutoscaler (hpa.yaml) owns the replica count; overlays
  # without one set it (dev: 1).
  revisionHistoryLimit: 5
  # A new version that never becomes ready (a model the server refuses stops
  # start-up, so the pod never reports SERVING) stalls the rollout with the
  # old pods still serving, and is reported as failed after this long.
  progressDeadlineSeconds: 600
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: air2
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: air2
        app.kubernetes.io/component: server
      annotations:
        # For Prometheus' kubernetes_sd "annotations" convention; with the
        # Prometheus Operator use a PodMonitor on the "metrics" port instead.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: air2
      automountServiceAccountToken: false
      # Longer than server.drain_timeout_s (20 s): on SIGTERM the server
      # reports NOT_SERVING, sends HTTP/2 GOAWAY and answers every request in
      # flight, then exits; the kubelet's SIGKILL comes only after 30 s.
      # No preStop hook: the server drains itself, and gRPC clients treat
      # GOAWAY as "reconnect elsewhere", so there is nothing to wait for. Add
      # `lifecycle: {preStop: {sleep: {seconds: 5}}}` (and raise this period
      # by as much) only for clients behind a plain L4 balancer that keep
      # sending new connections to a terminating pod.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: air2
              app.kubernetes.io/component: server
      containers:
        - name: air2
          image: air2:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve", "--config", "/etc/air2/air2.toml"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          env:
            # ONNX Runtime threads per session = the CPU limit (whole cores,
            # rounded up), so a pod never runs more inference threads than it
            # may use; models.sessions stays 1. Overlays that change the limit
            # need not touch this.
            - name: AIR2__MODELS__INTRA_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            # Rasterizer tasks likewise (0 would mean all the node's cores
            # where the runtime does not see the cgroup limit).
            - name: AIR2__SERVER__RASTER_WORKERS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
          # requests = limits: Guaranteed QoS, no CPU overcommit under a
          # latency target. Sizing: docs/operations.md#metrics-and-sizing.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 1Gi
          # grpc.health.v1 is NOT_SERVING until the models are loaded and
          # warmed up, and again from the start of a drain.
          startupProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: air2.v1.PredictionService
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/air2
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: air2-config
        # The root filesystem is read-only; nothing is expected to write, but
        # a small scratch /tmp keeps a library that does from failing.
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
