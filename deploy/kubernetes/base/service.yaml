# Headless: DNS returns every ready pod's address, so gRPC clients balance per
# request themselves (e.g. target "dns:///air2.NAMESPACE.svc.cluster.local:50051"
# with the round_robin policy). A ClusterIP Service would not spread load:
# kube-proxy balances connections, and a gRPC client keeps one HTTP/2
# connection for all its requests. Alternatives: an L7 proxy or mesh that
# balances per request (Envoy, Linkerd, Istio); a mesh balances the traffic
# of a normal ClusterIP Service, so add one next to this (the same file
# without `clusterIP: None`, another name) for meshed clients. See
# docs/operations.md#scaling-out.
apiVersion: v1
kind: Service
metadata:
  name: air2
  labels:
    app.kubernetes.io/name: air2
    app.kubernetes.io/component: server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: air2
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
