# The model files, shared read-only by every replica. The storage class must
# support ReadOnlyMany (NFS, CephFS, a cloud file store, or a snapshot-backed
# block class that allows it). Layout: one folder per model release, never
# changed once written, named in deployment-patch.yaml:
#   /models/v1/air.onnx  /models/v1/air2.onnx
#   /models/v2/air.onnx  /models/v2/air2.onnx
# Fill it with a one-off Pod that mounts the claim read-write, e.g.
#   kubectl -n air2 cp air2.onnx loader:/models/v2/air2.onnx
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: air2-models
  labels:
    app.kubernetes.io/name: air2
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 1Gi
