# OPTIONAL, not in kustomization.yaml: scale on requests in the pipeline
# (air2_in_flight_requests, a per-pod gauge) instead of CPU. It needs the
# custom metrics API, e.g. prometheus-adapter with a rule like:
#
#   rules:
#     - seriesQuery: 'air2_in_flight_requests{namespace!="",pod!=""}'
#       resources:
#         overrides:
#           namespace: {resource: namespace}
#           pod: {resource: pod}
#       name:
#         as: air2_in_flight_requests
#       metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
#
# and Prometheus scraping the pods with namespace and pod labels (the
# prometheus.io/* annotations, or a PodMonitor). Check with
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/NS/pods/*/air2_in_flight_requests"
# Target: server.max_concurrent_requests is 2, so an average of 1 in flight
# keeps half the pipeline free; air2_queued_requests > 0 means it is full.
# Use it in place of hpa.yaml (two HPAs must not target one Deployment): in
# an overlay, list this file as a resource and delete the base HPA, or
# replace hpa.yaml's metrics with these.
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
    - type: Pods
      pods:
        metric:
          name: air2_in_flight_requests
        target:
          type: AverageValue
          averageValue: "1"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 80
