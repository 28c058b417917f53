# Scale on CPU: inference and rasterization are CPU-bound, and requests =
# limits, so utilisation is of the whole limit. For a latency target, scaling
# on requests in flight tracks queueing better: hpa-inflight.yaml.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: air2
  labels:
    app.kubernetes.io/name: air2
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: air2
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      # Model loading and warm-up take seconds; do not flap.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
