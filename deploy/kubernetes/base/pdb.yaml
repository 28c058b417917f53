# At most one pod down for voluntary disruptions (node drains, upgrades);
# maxUnavailable rather than minAvailable so a 1-replica overlay can still be
# drained.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: air2
  labels:
    app.kubernetes.io/name: air2
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: air2
      app.kubernetes.io/component: server
