# Development: one small replica with the built-in models, no autoscaler.
#   kubectl create namespace air2-dev
#   kubectl apply -k deploy/kubernetes/overlays/dev
# The image is the locally built air2:0.1.0 (`kind load docker-image
# air2:0.1.0` or `minikube image load air2:0.1.0`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: air2-dev
resources:
  - ../../base
labels:
  - pairs:
      app.kubernetes.io/instance: air2-dev
    includeSelectors: false
replicas:
  - name: air2
    count: 1
images:
  - name: air2
    newTag: 0.1.0
patches:
  - path: deployment-patch.yaml
  - path: hpa-delete.yaml
