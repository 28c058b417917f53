apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: air2
spec:
  minReplicas: 3
  maxReplicas: 20
