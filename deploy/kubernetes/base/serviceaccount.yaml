# air2 calls no Kubernetes API: its own account, with no token mounted.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: air2
  labels:
    app.kubernetes.io/name: air2
automountServiceAccountToken: false
