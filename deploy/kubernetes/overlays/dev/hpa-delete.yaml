# A fixed single replica in dev: no autoscaler.
$patch: delete
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: air2
