# Production: autoscaled from 3 replicas, 4 cores each, models from a volume.
#   kubectl create namespace air2
#   kubectl apply -k deploy/kubernetes/overlays/prod
# Set the image to your registry's (newName) and release (newTag). Model
# upgrades and rollback: docs/operations.md#upgrading-and-rolling-back-models.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: air2
resources:
  - ../../base
  - models-pvc.yaml
labels:
  - pairs:
      app.kubernetes.io/instance: air2-prod
    includeSelectors: false
images:
  - name: air2
    newName: registry.example.com/air2
    newTag: 0.1.0
patches:
  - path: deployment-patch.yaml
  - path: hpa-patch.yaml
