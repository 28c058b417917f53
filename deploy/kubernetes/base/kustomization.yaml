# Kustomize base of the air2 service (Kubernetes 1.31 or newer; validated
# offline against the 1.31 and 1.37 schemas by scripts/check-deploy.sh).
# Use an overlay: kubectl apply -k deploy/kubernetes/overlays/prod
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: air2
      app.kubernetes.io/managed-by: kustomize
    # Selectors are written out in the manifests and never change.
    includeSelectors: false
resources:
  - serviceaccount.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# Not listed: hpa-inflight.yaml (needs prometheus-adapter; see its header).
configMapGenerator:
  # The container's default config (a copy of deploy/air2.toml, kept equal by
  # scripts/check-deploy.sh), mounted at /etc/air2. The generated name carries
  # a content hash, so a config change rolls the Deployment.
  - name: air2-config
    files:
      - air2.toml
